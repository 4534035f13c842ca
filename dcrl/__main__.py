"""`python -m dcrl` is the `dcrl` command."""

from dcrl.cli import main

main()
