from dronehold.cli import main

raise SystemExit(main())
