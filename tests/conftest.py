import os
from pathlib import Path

# Compile Warp kernels once per clone (CI counts the compiles only once).
os.environ.setdefault("WARP_CACHE_PATH", str(Path(__file__).resolve().parent.parent / ".warp_cache"))
os.environ.setdefault("OMP_NUM_THREADS", "1")
