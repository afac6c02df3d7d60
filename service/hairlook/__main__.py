from hairlook.cli import main

raise SystemExit(main())
