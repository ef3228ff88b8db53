"""`python -m gcsa_hloc.capture --scene DIR [--sessions ...]`: check and summarise a scene."""
from .session import cli

cli()
