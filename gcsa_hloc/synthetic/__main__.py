"""`python -m gcsa_hloc.synthetic --output DIR [--preset P] [--seed N] [--<param> V ...]`."""
from .scene import cli

cli()
