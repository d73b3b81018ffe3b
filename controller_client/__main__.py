"""``python -m controller_client``: the same as ``footholds client``."""

from controller_client.cli_client import main

raise SystemExit(main())
