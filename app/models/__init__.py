"""Qt-free models behind the GUI: coverage, marking, shot quality, application state."""
