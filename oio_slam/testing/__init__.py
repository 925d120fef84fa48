"""Test helpers that reach simulated devices through real pyserial.

- :class:`oio_slam.testing.pty.PtyDevice`: a pty pair serving any ByteDevice (POSIX only).
- ``oiosim://NAME``: an in-process pyserial URL handler (:mod:`.protocol_oiosim`).
- :func:`oio_slam.testing.harness.simulated_hardware`: both simulated devices for one world.
"""
