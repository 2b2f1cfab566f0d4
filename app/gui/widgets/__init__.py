"""Widgets of the desktop application: views of Qt-free models, no business logic."""
