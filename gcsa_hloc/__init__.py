"""GCSA re-ranking with side information for hloc, on LaMAR-format scenes."""
import logging
import os

# Tensors of 2 MB and more on transparent huge pages (PyTorch's CPU allocator reads this once,
# when torch loads: import gcsa_hloc first), so a fresh large tensor does not cost a page fault
# per 4 kB (docs/performance.md). Memory layout only, the same numbers; a value the user set
# is kept.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")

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
