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
"""
from __future__ import annotations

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


class Pruned(NamedTuple):
    """The read leaves of one fixed set and the program that takes them; handle(*rest) runs it."""
    kept: list
    program: Callable
    num_leaves: int  # leaves of the fixed set before pruning

    def __call__(self, *rest):
        return self.program(self.kept, *rest)


class ReadLeavesJit:
    """jit(fn) whose first arguments (the fixed set: parameters, support cache) are pruned to the leaves fn
    reads, once per set of them."""

    def __init__(self, fn: Callable, max_traces: int | None = None):
        self.fn, self.max_traces = fn, max_traces
        self._programs: dict = {}  # structure, shapes and dtypes of (fixed, rest) -> (mask, program)
        self._last: tuple | None = None  # (fixed, rest's structure and signature, Pruned) of the last call

    def prune(self, fixed: tuple, rest: tuple) -> Pruned:
        """fixed: the arguments kept across calls; rest: one call's other arguments (their structure,
        shapes and dtypes decide what fn reads, e.g. cached instruction features instead of tokens)."""
        leaves, tree = jax.tree.flatten(fixed)
        rest_leaves, rest_tree = jax.tree.flatten(rest)
        key = (tree, rest_tree, _signature(leaves), _signature(rest_leaves))
        if key not in self._programs:
            mask = read_mask(lambda f, r: self.fn(*f, *r), fixed, rest)[:len(leaves)]
            self._programs[key] = mask, self._program(tree, leaves, mask)
        mask, program = self._programs[key]
        return Pruned([x for x, read in zip(leaves, mask) if read], program, len(leaves))

    def _program(self, tree, leaves, mask) -> Callable:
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
            kept = iter(kept)
            full = [jnp.zeros(dropped[i].shape, dropped[i].dtype) if i in dropped else next(kept)
                    for i in range(len(mask))]
            return self.fn(*jax.tree.unflatten(tree, full), *rest)

        return jax.jit(run)

    def programs(self) -> list:
        """The jitted programs built so far, one per structure (probing: `_cache_size()` counts compiles)."""
        return [program for _, program in self._programs.values()]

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
