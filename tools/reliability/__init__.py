"""The reliability suite (``binpick soak``): soak run, fault matrix and fuzzing, bounded and loopback only.

One module per concept: ``daemon_proc`` (the daemon as a subprocess on a derived configuration), ``plc`` (PLC
clients doing the target handshake and the lost/duplicate check), ``soak``, ``faults``, ``modbus_fuzz`` and
``reader_fuzz``; ``inject_camera`` runs the real daemon with the replay backend's fault injection switched on.
"""
