from offboard.cli import main

raise SystemExit(main())
