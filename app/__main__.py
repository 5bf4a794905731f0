"""`python -m app` is the `rune` command."""

from app.cli import main

if __name__ == "__main__":
    main()
