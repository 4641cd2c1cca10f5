"""``python -m fnc_service serve ...``: the same entry point as the ``fnc-service`` script."""

from fnc_service.daemon.signals import main

if __name__ == "__main__":
    raise SystemExit(main())
