"""One module per `tau0` subcommand."""
