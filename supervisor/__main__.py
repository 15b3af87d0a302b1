"""``python -m supervisor``: the ``policylib-supervisor`` command."""

from supervisor.cli import main

main()
