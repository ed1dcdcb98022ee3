"""`python -m companion` is the `companion` console script."""

from companion.cli import main

raise SystemExit(main())
