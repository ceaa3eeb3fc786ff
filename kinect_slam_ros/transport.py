"""The DDS transport for images: Fast DDS with a shared-memory segment large enough for them.

Fast DDS (the default RMW of Jazzy) puts a message into shared memory only when it fits the
segment, 512 KB by default; a 640x480 colour image is 0.9 MB and a float depth image 1.2 MB, so
between processes they travel over UDP loopback in fragments, and a burst of them overflows the
socket buffer: best-effort images are then lost and reliable ones wait for the next heartbeat
(about 3 s). fastdds_large_data.xml gives each participant a 16 MiB segment: a publisher's
five queued VGA colour + float depth pairs (10.5 MB), and three participants within Docker's
default 64 MB /dev/shm (where a segment does not fit, Fast DDS logs an error and uses UDP).

use_large_data_profile() selects it for this process before rclpy.init, unless the user
configured DDS already (a profiles file, FASTDDS_BUILTIN_TRANSPORTS, or another RMW).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import MutableMapping

PROFILE = Path(__file__).with_name('fastdds_large_data.xml')
PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
FAST_DDS = ('', 'rmw_fastrtps_cpp', 'rmw_fastrtps_dynamic_cpp')


def use_large_data_profile(environ: MutableMapping[str, str] = os.environ) -> bool:
    """Point Fast DDS at PROFILE unless DDS is configured already; True when it did.

    Only participants created afterwards (rclpy.init) use it; processes started from here
    inherit it."""
    if (environ.get('RMW_IMPLEMENTATION', '') not in FAST_DDS
            or any(name in environ for name in PROFILE_VARIABLES)
            or 'FASTDDS_BUILTIN_TRANSPORTS' in environ or not PROFILE.is_file()):
        return False
    environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(PROFILE)
    return True
