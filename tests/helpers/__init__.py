"""Test-only helpers: the shared state-only config and tree checks (common), the subprocess scripts
of the checkpoint-kill, multi-device and toy-result tests, and background jobs (background)."""
