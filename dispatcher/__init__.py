"""pitdispatch's dispatcher: the ``pitdispatch`` command line and, later, the fleet service.

This package's ``__init__`` imports nothing, so ``pitdispatch plan`` and
``pitdispatch matrix`` load only the planner (and matplotlib for ``--plot``);
the Zenoh transport is imported only by the subcommands that talk to it.
"""
