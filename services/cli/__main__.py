"""``python -m services.cli``: the ``ag`` command."""

from services.cli.main import main

raise SystemExit(main())
