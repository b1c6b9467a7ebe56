"""Code the tests share; pytest fixtures live in ``tests/conftest.py``, and no test file imports another.

``env`` (the project, ``../shared/real``, CI), ``processes`` (ports, stopping daemon subprocesses), ``modbus``
(targets and cycles as the pipeline hands them to a publisher), ``chromium`` (the status page in a real
browser), ``fake_cameras`` (a fake depthai), ``rtde_emulator`` (an emulated UR controller), ``synth_check`` (an
independent check of generated recordings).
"""
