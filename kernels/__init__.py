"""The physics: Warp kernels of the truss (one section, the full ring) and their data; no RL here.

Warp is imported by the modules that launch kernels (section, ring, newton_*), not by the package:
the data files (configfile, geometry) and the bounds (bounds) read without it, so a command refuses
bad input before Warp loads. Each of those modules calls `quiet_warp()` when it imports Warp.
"""

import os


def quiet_warp():
    """Warp, with its per-module load messages off (they drown a command's own progress lines);
    TRUSS_WARP_VERBOSE=1 restores them."""
    import warp as wp

    if os.environ.get("TRUSS_WARP_VERBOSE", "0") != "1":
        wp.config.log_level = wp.LOG_WARNING
    return wp
