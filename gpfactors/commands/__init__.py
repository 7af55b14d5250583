"""One module per `gpfactors` verb: HELP, add_arguments(parser), run(args) -> int."""
