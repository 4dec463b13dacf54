"""MJCF files of the built-in systems (data only; found via importlib.resources)."""

from importlib.resources import files


def path(name: str) -> str:
    """Filesystem path of ``models_xml/<name>.xml``."""
    return str(files(__name__) / f"{name}.xml")
