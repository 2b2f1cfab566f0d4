"""btfcap's faces: the command line (app.cli) and the desktop application (app.gui)."""
