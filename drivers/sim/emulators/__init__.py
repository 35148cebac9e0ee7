"""Wire-level device emulators over pty pairs, with fault injection (see `base.PtyEmulator`)."""
