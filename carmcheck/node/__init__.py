"""The DICOM node (``carmcheck serve``): a Storage SCP that checks each C-arm's pair as it arrives.

spool.py      the spool folder: durable writes, names without patient data, the layout
cases.py      the on-disk state of each pair or image (received -> paired -> reported -> done)
events.py     one event model for the log line, the ``--json`` status line and the result files
scp.py        the pynetdicom Storage SCP (C-ECHO, C-STORE, calling AE titles)
service.py    the node itself: arrivals, pairing, checks, reports, hooks, timeouts, recovery
"""
