"""The workflow pages of the main window, one module each."""
