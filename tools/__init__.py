"""The evidence and analysis tools: `companion demo`, `sitl`, `analyze`, `replay`,
`campaign`, `fuzz` and `bench`. Installed as `companion_tools` (the source stays `tools/`),
so every import inside is relative."""

from pathlib import Path

_HERE = Path(__file__).resolve().parent

# The bundled configurations: inside the installed package, or the checkout's `configs/`.
CONFIGS = _HERE / "configs" if (_HERE / "configs").is_dir() else _HERE.parent / "configs"
