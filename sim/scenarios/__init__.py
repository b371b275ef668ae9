"""The missions the simulator ships, by name (``rescue``, ``mapping-exp1``, ``mapping-exp2``)."""

from pathlib import Path

FOLDER = Path(__file__).resolve().parent  # kb.resolve(name, ..., scenarios=FOLDER) finds <name>.toml here
