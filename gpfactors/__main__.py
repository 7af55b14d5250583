from gpfactors.cli import main

raise SystemExit(main())
