from footholds.cli import main

raise SystemExit(main())
