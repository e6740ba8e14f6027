"""Child processes for the kill batteries, forked from a server that imported the package once.

A fresh interpreter spends 4-8 s importing torch, torchrl and the package on a 2-core
machine; a battery that kills ten writers spent most of its minute there. The children
forked from ``forkserver`` (which imported them once, before any torch thread started) run
the same code and are killed with the same SIGKILL.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.util

_CONTEXT = multiprocessing.get_context("forkserver")
_CONTEXT.set_forkserver_preload(
    ["torch", "tensordict", "torchrl", "torchrl_pref", "tests._writers"]
)
# The server's socket directory, made now in the system's temporary directory (and removed
# at exit): made later, it would land in a test's tmp_path (conftest.py), gone by then.
multiprocessing.util.get_temp_dir()


def start(target, *args) -> multiprocessing.Process:
    """``target(*args)`` in a child forked from the preloaded server (a module-level function)."""
    process = _CONTEXT.Process(target=target, args=args, daemon=True)
    process.start()
    return process


def ready_event():
    """An event a child sets once it is about to do the work the battery interrupts."""
    return _CONTEXT.Event()
