"""`python -m wadc` is the `wadc` command."""
from wadc.cli import main

main()
