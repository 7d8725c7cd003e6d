"""The config file's schema: one model per table, each validated once at start (docs/architecture.md, "Config").

``project.ProjectConfig`` is the whole file; ``twin``, ``render``, ``evaluator``, ``fusion``, ``executor``,
``control`` and ``perception`` are the tables of the service each names. They live here, at the bottom layer, so that
the arrows run one way: every service and tool imports the schema, and the schema imports no service.
"""
