"""Speed and difficulty benchmarks, each printing one table of what it compares:
`python -m benchmarks.<name> --help` from the repository root."""
import gcsa_hloc  # first, before torch loads: a `python -m benchmarks.<name>` start prepares
#                   the process there (gcsa_hloc.prepare_program)

__version__ = gcsa_hloc.__version__
