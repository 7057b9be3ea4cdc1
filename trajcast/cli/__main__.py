"""``python -m trajcast.cli``: the ``trajcast`` command (the tests and the demo start it so)."""

from trajcast.cli import main

raise SystemExit(main())
