from capsviz.cli import main

raise SystemExit(main())
