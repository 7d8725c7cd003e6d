"""Task files: ``configs/tasks/<name>.toml`` (format: ``configs/tasks/README.md``), validated once and cached."""

from __future__ import annotations

import functools
from pathlib import Path

from shared.config import read_toml, validate
from shared.errors import ConfigError, TaskError
from shared.tasks.objects import TASKS_DIR, MeshObject
from shared.tasks.spec import TaskSpec


def load_task_file(path: Path) -> TaskSpec:
    """Load and validate a task file: errors name the file and the field."""
    task = validate(TaskSpec, read_toml(path), str(path))
    for i, obj in enumerate(task.objects):
        if isinstance(obj, MeshObject):
            obj._base = path.parent
            try:
                obj._mesh()
            except (ConfigError, OSError, ValueError) as exc:
                raise ConfigError(f"{path}: objects.{i}.mesh: {exc}") from None
    return task


@functools.cache
def _load(path: Path) -> TaskSpec:
    return load_task_file(path)


def task_names(directory: Path = TASKS_DIR) -> list[str]:
    return sorted(p.stem for p in directory.glob("*.toml"))


def load_task(name: str, directory: Path = TASKS_DIR) -> TaskSpec:
    path = directory / f"{name}.toml"
    if not path.exists():
        known = ", ".join(task_names(directory)) or "none"
        raise TaskError(f"unknown task {name!r} (known: {known})")
    try:
        task = _load(path)
    except ConfigError as exc:
        raise TaskError(str(exc)) from None
    if task.name != name:
        raise TaskError(f"{path}: name {task.name!r} does not match the file name")
    return task
