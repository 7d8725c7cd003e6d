"""The render farm: workers that mirror the twin's state by version and draw candidates over the virtual views."""
