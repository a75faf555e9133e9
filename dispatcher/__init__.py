"""pitdispatch's dispatcher: protocol, transport, planning pool, service, server, CLI, dashboard.

The rooms and the rules between them: docs/ARCHITECTURE.md. This package's
``__init__`` imports nothing, so ``pitdispatch plan`` and ``pitdispatch
matrix`` load only the planner, the site reader and settings (and matplotlib
for ``--plot``); the Zenoh transport is imported only by the subcommands that
talk to it.
"""
