from s3tracker.cli import main

raise SystemExit(main())
