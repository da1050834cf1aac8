"""Test helpers: ``tiny`` (the tiny config and the ways tests run it, imported by test modules
and ``conftest.py``); ``ddp_probe`` and ``killer`` run in the ``simulus fit`` subprocesses of the
DDP and kill tests (this folder on their PYTHONPATH, or run as a script)."""
