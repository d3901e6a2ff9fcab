"""RoBERTa for reference ports (PointRefer, GREAT), built from a local folder the user names — never downloaded.

The ports fine-tune (PointRefer) or freeze (GREAT) ``roberta-base``; its weights are inside their checkpoints, so
only the architecture (``config.json``) and the tokenizer files are needed: place ``config.json`` plus ``vocab.json``
and ``merges.txt`` (or ``tokenizer.json``) of a ``roberta-base`` download in one folder, and give it as
``text_encoder=FOLDER`` (``--text-encoder`` on the command line) or in ``$AFFVIZ_ROBERTA``.

``transformers`` is imported inside the functions, so importing this module (and every port) stays cheap.
"""
from __future__ import annotations

import os
from pathlib import Path

from affviz.models.registry import ModelError

__all__ = ["ENV_VAR", "resolve_roberta_folder", "load_roberta"]

ENV_VAR = "AFFVIZ_ROBERTA"
_TOKENIZER_SETS = (("vocab.json", "merges.txt"), ("tokenizer.json",))
_WHAT = ("a folder with config.json plus the tokenizer files vocab.json and merges.txt (or tokenizer.json), e.g. "
         "copied from a 'roberta-base' download (model weights are not needed: they come from the checkpoint)")


def _fix() -> str:
    return f"put {_WHAT} and pass it as text_encoder=FOLDER (--text-encoder FOLDER) or set {ENV_VAR}=FOLDER"


def resolve_roberta_folder(path: str | Path | None = None) -> Path:
    """The RoBERTa folder to use: ``path`` if given, else ``$AFFVIZ_ROBERTA``; checked for the files it needs.

    Raises :class:`ModelError` saying which files are missing and where to put them.
    """
    source = "the given text encoder folder"
    if path is None or str(path) == "":
        env = os.environ.get(ENV_VAR, "")
        if not env:
            raise ModelError(f"no RoBERTa folder given (text_encoder=None and ${ENV_VAR} is not set)", fix=_fix())
        path, source = env, f"${ENV_VAR}"
    folder = Path(path).expanduser()
    if not folder.is_dir():
        raise ModelError(f"{source} is not a folder" + (" (it does not exist)" if not folder.exists() else ""),
                         file=folder, fix=_fix())
    missing = []
    if not (folder / "config.json").is_file():
        missing.append("config.json")
    if not any(all((folder / f).is_file() for f in group) for group in _TOKENIZER_SETS):
        missing.append("vocab.json + merges.txt (or tokenizer.json)")
    if missing:
        raise ModelError(f"the RoBERTa folder ({source}) lacks {' and '.join(missing)}", file=folder,
                         fix=f"copy {' and '.join(missing)} of a 'roberta-base' download into {folder} "
                             "(weights are not needed: they come from the checkpoint)")
    return folder


def load_roberta(folder: str | Path):
    """``(RobertaModel, tokenizer)`` from ``folder``: the architecture of its ``config.json`` with random weights
    (to be overwritten by a checkpoint; nothing is downloaded) and ``AutoTokenizer`` on its tokenizer files."""
    from affviz.models.text_encoder import offline

    offline()
    folder = resolve_roberta_folder(folder)
    try:
        from transformers import AutoTokenizer, RobertaConfig, RobertaModel
    except ImportError as exc:
        raise ModelError("the 'transformers' package is not installed", fix="pip install transformers") from exc
    try:
        config = RobertaConfig.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # transformers raises OSError/ValueError/JSONDecodeError
        raise ModelError(f"config.json is not a readable RoBERTa config ({exc})", file=folder / "config.json",
                         fix="use the config.json of a 'roberta-base' download") from exc
    try:
        tokenizer = AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:
        raise ModelError(f"the tokenizer files cannot be loaded ({exc})", file=folder,
                         fix="use vocab.json + merges.txt (or tokenizer.json) of a 'roberta-base' download") from exc
    return RobertaModel(config), tokenizer
