from softscope.cli import main

raise SystemExit(main())
