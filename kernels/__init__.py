"""The physics: Warp kernels of the truss (one section, the full ring) and their data; no RL here."""

import os

import warp as wp

# Warp's per-module load messages drown a command's own progress lines; TRUSS_WARP_VERBOSE=1 restores them.
if os.environ.get("TRUSS_WARP_VERBOSE", "0") != "1":
    wp.config.log_level = wp.LOG_WARNING
