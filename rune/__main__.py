"""`python -m rune` is the `rune` command."""

from rune.cli import main

if __name__ == "__main__":
    main()
