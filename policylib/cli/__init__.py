"""The ``policylib`` command line: the app in :mod:`policylib.cli.app`, one module per command
group, the exit codes and error line in :mod:`policylib.exitcodes`, logging and the shared
options in :mod:`policylib.cliopts`, and the rest the commands share in :mod:`policylib.cli.common`."""
