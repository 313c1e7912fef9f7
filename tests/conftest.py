"""Session-wide test set-up: a persistent XLA compilation cache.

XLA compile time dominates this suite on CPU, and many tests build the same programs (the same
environment or agent configuration in several modules). A persistent compilation cache lets
every program after the first load from disk; it lives in pytest's cache directory
(``.pytest_cache/d/xla``), so later sessions start warm, and in a temporary directory under
``-p no:cacheprovider``. It must be set before anything is compiled, hence this hook.
Compiled executables are keyed by their HLO, compile options and backend, so a cached program
computes exactly what a fresh compile would.
"""

from __future__ import annotations

import tempfile

import jax
import pytest


def pytest_configure(config: pytest.Config) -> None:
    cache = getattr(config, "cache", None)
    path = cache.mkdir("xla") if cache is not None else tempfile.mkdtemp(prefix="xla-")
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
