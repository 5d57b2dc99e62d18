"""Model checkpoints: a directory with ``model.safetensors`` and ``config.json`` (CONTRACT §7:
safetensors only, nothing is unpickled). Shared by the IDVM and the vtdit generator."""

from __future__ import annotations

import json
from pathlib import Path

from tacodata.dataset import staged_dir
from tacodata.errors import TacoError

WEIGHTS = "model.safetensors"
CONFIG = "config.json"


def save(model, config: dict, path: Path, *, fmt: str, version: int, training: dict | None = None) -> Path:
    """Write the checkpoint directory ``path`` (must not exist) through a staging directory."""
    from safetensors.torch import save_file

    path = Path(path)
    if path.exists():
        raise TacoError(f"{path}: already exists (choose a new checkpoint path)")
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    doc = {"format": fmt, "version": version, "config": config, "training": training or {}}
    with staged_dir(path) as staging:
        save_file(state, str(staging / WEIGHTS), metadata={"format": fmt})
        (staging / CONFIG).write_text(json.dumps(doc, indent=2) + "\n")
    return path


def read_doc(path: Path, *, fmt: str, version: int, kind: str, command: str) -> dict:
    """The checkpoint's config.json document, checked for format and version. ``kind`` names the
    model with its article ("an IDVM"), ``command`` the command that writes such checkpoints."""
    path = Path(path)
    if not path.is_dir():
        raise TacoError(f"{path}: no {kind.split(' ', 1)[1]} checkpoint there (expected a directory written by "
                        f"`{command}`)")
    cfile = path / CONFIG
    try:
        doc = json.loads(cfile.read_text())
    except FileNotFoundError:
        raise TacoError(f"{path}: no {CONFIG} (not {kind} checkpoint)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise TacoError(f"{cfile}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise TacoError(f"{cfile}: not {kind} checkpoint (format is not {fmt!r})")
    if doc.get("version") != version:
        raise TacoError(f"{cfile}: checkpoint version {doc.get('version')!r}, this tacodata reads {version}")
    if not isinstance(doc.get("config"), dict):
        raise TacoError(f"{cfile}: no config object")
    return doc


def load_weights(model, path: Path):
    """Load ``path/model.safetensors`` into ``model`` after checking every name and shape."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    wfile = Path(path) / WEIGHTS
    if not wfile.is_file():
        raise TacoError(f"{path}: no {WEIGHTS}")
    try:
        state = load_file(str(wfile))
    except (SafetensorError, OSError) as exc:
        raise TacoError(f"{wfile}: unreadable safetensors file ({exc})") from None
    expected = model.state_dict()
    missing, extra = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
    if missing or extra:
        raise TacoError(f"{wfile}: weights do not match the config (missing {missing[:3]}, unexpected {extra[:3]})")
    for k, v in state.items():
        if v.shape != expected[k].shape:
            raise TacoError(f"{wfile}: {k} has shape {tuple(v.shape)}, the config needs {tuple(expected[k].shape)}")
    model.load_state_dict(state)
    return model
