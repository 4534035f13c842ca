"""`python -m dcrl` is the `dcrl` command."""

from dcrl.app.cli import main

main()
