"""One module per ``moose-hil`` subcommand: ``add_parser(subparsers)`` declares the command
and its options, ``cmd_NAME(args)`` runs it. What a command needs of the models, casadi,
rerun or Dask is imported when it runs, so that ``moose-hil --help`` and the small commands
start quickly."""
