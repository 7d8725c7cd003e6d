"""The six AntiGrounding services; each ``services/<name>/`` has ``__main__.py``, ``config.py``, ``service.py``, ``README.md``."""
