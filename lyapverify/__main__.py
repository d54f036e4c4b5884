from lyapverify.cli import main

raise SystemExit(main())
