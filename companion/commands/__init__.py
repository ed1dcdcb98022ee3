"""One module per `companion` command; each exposes `register(subparsers, common)`."""
