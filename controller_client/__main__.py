"""``python -m controller_client``: the same as ``footholds client``."""

import os

# Process entry point: idle OpenMP threads must sleep, not spin, on small shared
# CPUs (measured: 100 k points into the map took 187 ms instead of 4.7 ms with
# two spinning threads on 2 cores). Set before torch is imported; a value the
# user exported wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from controller_client.cli_client import main  # noqa: E402

raise SystemExit(main())
