"""Jitted calls that hand over only the array leaves the function reads.

A jitted call flattens and checks every leaf of its arguments on the host, read or not; XLA prunes
unread arguments from the executable, not from the call. An action chunk with a folded support
cache reads about half of the parameter and cache leaves (the fold replaces the velocity blocks'
attention weights and the prototypes' K/V), so the sampler drops the rest once per parameter and
support set and each chunk call hands over the remainder.

    call = ReadLeavesJit(fn)                          # fn(params, cache, obs, rng)
    out = call((params, cache), obs, rng)             # == jax.jit(fn)(params, cache, obs, rng); prunes
                                                      # (params, cache) on the first call, reuses it after
    handle = call.prune((params, cache), (obs, rng))  # or explicitly: handle(obs, rng)

With pack=True the read leaves are also concatenated, once per set, into one flat buffer per dtype that
the program slices back into arrays: a call then hands over a few buffers instead of about a hundred.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax.extend.core import Var


def read_mask(fn: Callable, *args) -> list[bool]:
    """Per flat leaf of args: whether fn reads it (backward liveness over fn's jaxpr from its outputs;
    a nested call, loop or effectful equation counts as reading all of its operands)."""
    leaves, tree = jax.tree.flatten(args)
    jaxpr = jax.make_jaxpr(lambda *xs: fn(*jax.tree.unflatten(tree, xs)))(*leaves).jaxpr
    live = {v for v in jaxpr.outvars if isinstance(v, Var)}
    for eqn in reversed(jaxpr.eqns):
        if eqn.effects or any(v in live for v in eqn.outvars):
            live.update(v for v in eqn.invars if isinstance(v, Var))
    return [v in live for v in jaxpr.invars]


def _signature(leaves: list) -> tuple:
    """(shape, dtype) of every leaf: with the tree structure, what decides which leaves fn reads."""
    return tuple((jnp.shape(x), x.dtype if hasattr(x, "dtype") else jnp.result_type(x)) for x in leaves)


PACK_ALIGN = 128  # elements: each packed leaf starts at a multiple of this (512 bytes in float32)


class Pruned(NamedTuple):
    """The read leaves of one fixed set (or, packed, their flat buffers) and the program that takes them;
    handle(*rest) runs it."""
    kept: list
    program: Callable
    num_leaves: int  # leaves of the fixed set before pruning

    def __call__(self, *rest):
        return self.program(self.kept, *rest)


class ReadLeavesJit:
    """jit(fn) whose first arguments (the fixed set: parameters, support cache) are pruned to the leaves fn
    reads, once per set of them."""

    def __init__(self, fn: Callable, max_traces: int | None = None, pack: bool = False):
        self.fn, self.max_traces, self.pack = fn, max_traces, pack
        self._programs: dict = {}  # structure, shapes and dtypes of (fixed, rest) -> (mask, program, packer)
        self._last: tuple | None = None  # (fixed, rest's structure and signature, Pruned) of the last call

    def prune(self, fixed: tuple, rest: tuple) -> Pruned:
        """fixed: the arguments kept across calls; rest: one call's other arguments (their structure,
        shapes and dtypes decide what fn reads, e.g. cached instruction features instead of tokens)."""
        leaves, tree = jax.tree.flatten(fixed)
        rest_leaves, rest_tree = jax.tree.flatten(rest)
        key = (tree, rest_tree, _signature(leaves), _signature(rest_leaves))
        if key not in self._programs:
            mask = read_mask(lambda f, r: self.fn(*f, *r), fixed, rest)[:len(leaves)]
            layout = _pack_layout([x for x, read in zip(leaves, mask) if read]) if self.pack else None
            self._programs[key] = mask, self._program(tree, leaves, mask, layout), layout and _packer(layout)
        mask, program, packer = self._programs[key]
        kept = [x for x, read in zip(leaves, mask) if read]
        return Pruned(packer(kept) if packer else kept, program, len(leaves))

    def _program(self, tree, leaves, mask, layout) -> Callable:
        # unread leaves come back as zeros of their shape inside the program: never read, so XLA drops them
        dropped = {i: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)) for i, (x, read) in
                   enumerate(zip(leaves, mask)) if not read}

        traces = 0

        def run(kept, *rest):
            nonlocal traces
            traces += 1  # per program (chex.assert_max_traces would count every program's `run` as one)
            if self.max_traces and traces > self.max_traces:
                raise AssertionError(f"a pruned program of {self.fn.__name__} traced {traces} times; "
                                     f"expected at most max_traces={self.max_traces}")
            kept = iter(_unpack(kept, layout) if layout else kept)
            full = [jnp.zeros(dropped[i].shape, dropped[i].dtype) if i in dropped else next(kept)
                    for i in range(len(mask))]
            return self.fn(*jax.tree.unflatten(tree, full), *rest)

        return jax.jit(run)

    def programs(self) -> list:
        """The jitted programs built so far, one per structure (probing: `_cache_size()` counts compiles)."""
        return [program for _, program, _ in self._programs.values()]

    def __call__(self, fixed: tuple, *rest):
        """fn(*fixed, *rest) on the leaves of fixed that it reads. fixed is pruned again only when one of its
        arguments is another object or rest's structure, shapes or dtypes change. Pytrees are taken as
        immutable (JAX's convention): a dict changed in place keeps its pruned leaves; pass a new one.
        Checking the leaves instead would cost a flatten per call (158 us for the paper config's 311 on
        the CPU: as much as the pruning saves)."""
        rest_leaves, rest_tree = jax.tree.flatten(rest)
        sig, last = (rest_tree, _signature(rest_leaves)), self._last
        if (last is None or last[1] != sig or len(last[0]) != len(fixed)
                or any(a is not b for a, b in zip(last[0], fixed))):
            last = self._last = (fixed, sig, self.prune(fixed, rest))
        return last[2](*rest)


class _Slot(NamedTuple):
    buffer: int  # which flat buffer (one per dtype, in order of first appearance)
    offset: int
    shape: tuple


def _pack_layout(kept: list) -> tuple:
    """(dtypes of the buffers, buffer sizes, one _Slot per kept leaf): leaves of one dtype share a buffer,
    each starting at a multiple of PACK_ALIGN elements."""
    dtypes, sizes, slots = [], [], []
    for x in kept:
        dtype = jnp.result_type(x)
        if dtype not in dtypes:
            dtypes.append(dtype)
            sizes.append(0)
        b = dtypes.index(dtype)
        slots.append(_Slot(b, sizes[b], tuple(jnp.shape(x))))
        sizes[b] += -(-max(int(jnp.size(x)), 1) // PACK_ALIGN) * PACK_ALIGN
    return tuple(dtypes), tuple(sizes), tuple(slots)


def _packer(layout) -> Callable:
    """Jitted: the kept leaves -> the flat buffers of layout (zeros between the leaves)."""
    dtypes, sizes, slots = layout

    def pack(kept):
        buffers = [jnp.zeros((n,), d) for d, n in zip(dtypes, sizes)]
        for x, slot in zip(kept, slots):
            buffers[slot.buffer] = jax.lax.dynamic_update_slice(buffers[slot.buffer], jnp.ravel(x), (slot.offset,))
        return buffers

    return jax.jit(pack)


def _unpack(buffers: list, layout) -> list:
    """The kept leaves, sliced out of the flat buffers (inside the program)."""
    return [jax.lax.slice(buffers[s.buffer], (s.offset,), (s.offset + math.prod(s.shape),)).reshape(s.shape)
            for s in layout[2]]
