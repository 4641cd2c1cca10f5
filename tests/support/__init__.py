"""Test helpers shared by every test module: the real daemon subprocess and Zenoh helpers.

``from support.daemon import start_daemon`` (``tests/`` is on ``sys.path`` under pytest).
"""
