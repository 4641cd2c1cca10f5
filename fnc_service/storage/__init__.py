"""Durability: what an instance has acknowledged survives a crash.

=====================  ==========================================================
``store``              :class:`InstanceStore`, the one owner of an instance's durability
``journal``            the journal segments and their records
``snapshots``          the snapshot files and the names of an instance directory's files
``recovery``           rebuilding an instance directory's state after a crash
``datadir``            the data directory's lock (one daemon per directory)
=====================  ==========================================================
"""
