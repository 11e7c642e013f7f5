"""One module per `breastnav` subcommand: `add_arguments(parser)` and `run(args) -> int`."""
