"""``python -m mapping_service``: the same as ``footholds map``."""

from mapping_service.cli_map import main

raise SystemExit(main())
