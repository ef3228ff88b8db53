"""GCSA re-ranking with side information for hloc, on LaMAR-format scenes."""
import logging
import os
import sys


def prepare_program() -> None:
    """What a program of this project sets before torch loads: tensors of 2 MB and more on
    transparent huge pages (torch's CPU allocator reads THP_MEM_ALLOC_ENABLE once), so a fresh
    large tensor does not cost a page fault per 4 kB. Memory layout only, the same numbers; a
    value the user set is kept."""
    os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")


# `python -m gcsa_hloc.<module>` (or `pipelines.<name>`, `benchmarks.<name>`, whose packages
# import this one first) imports its packages while sys.argv[0] is still "-m": only such a
# program start prepares the process; a library import changes nothing.
if sys.argv[:1] == ["-m"]:
    prepare_program()

formatter = logging.Formatter(
    fmt="[%(asctime)s %(name)s %(levelname)s] %(message)s", datefmt="%Y/%m/%d %H:%M:%S"
)
handler = logging.StreamHandler()
handler.setFormatter(formatter)
handler.setLevel(logging.INFO)

logger = logging.getLogger("gcsa_hloc")
logger.setLevel(logging.INFO)
logger.addHandler(handler)
logger.propagate = False

__version__ = "0.1.0"
