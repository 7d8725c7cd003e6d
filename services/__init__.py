"""The seven AntiGrounding services and the tools above them (``services/cli``).

Each ``services/<name>/`` has ``__main__.py``, ``service.py`` and ``README.md``; its config table's model is
``shared/settings/<name>.py``.
"""
