"""`python -m rune` is the `rune` command."""

from rune.cli import main

main()
