from gleam_demo.demo import main

raise SystemExit(main())
