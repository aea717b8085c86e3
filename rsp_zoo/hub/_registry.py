"""The model registry: ``weights_manifest.json`` read, validated and queried.

The manifest is data (as open_clip's pretrained table is): one entry per model naming its timm
architecture, preprocessing, weight source, sha256, licence and the paper's numbers. Nothing
here touches the network or the weights; ``weights.py`` resolves weights. A user's own models live in
``cache_dir()/user_manifest.json`` (same schema, ``source.local_file``; written by :func:`add_user_model`),
read after the package manifest, which they may not shadow.

Entry fields (``ENTRY_SCHEMA``): ``architecture`` + ``model_kwargs`` (timm); ``input_size``,
``patch_size``, ``mean``, ``std``, ``interpolation``, ``crop_pct``, ``crop_mode`` (preprocessing,
as timm's pretrained_cfg); ``source`` = {``hf_hub``: {repo_id, filename, revision} or null,
``package_file``: a path relative to the package or null, ``release_url``, ``release_note``};
``sha256`` / ``size_bytes`` of the safetensors file the zoo loads (null until someone produced
it); ``release_sha256`` / ``release_size_bytes`` of the authors' file behind ``release_url``
(optional, null until pinned); ``license``; ``paper`` (reported numbers); ``recipe``; ``golden`` ([CLS] statistics of
``rsp_zoo.verify.golden_image``, see ``verify.golden_stats``, or null); optional ``aliases``.
"""

from __future__ import annotations

import copy
import difflib
import json
import os
import re
import warnings
from collections.abc import Mapping
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from rsp_zoo.errors import CachePathError
from rsp_zoo.hub._architectures import ARCHITECTURE_RE, is_number, is_positive_int, model_kwargs_problem

MANIFEST_ENV = "RSP_ZOO_MANIFEST"  # a path to another manifest, for tests and private zoos
HOME_ENV = "RSP_ZOO_HOME"
USER_MANIFEST = "user_manifest.json"  # in cache_dir(): the user's own models (add_user_model)

_SHA256_CHARS = set("0123456789abcdef")
# A model name or alias: it names a cache folder, so no "/", "\\", "..", NUL or leading dot.
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,127}")
# What preprocessing fields may say (timm.data's choices).
INTERPOLATIONS = ("bicubic", "bilinear", "nearest", "lanczos", "box", "hamming")
CROP_MODES = ("center", "squash", "border")

# field -> (allowed types, required). Checked by validate_entry; kept beside the loader so the
# schema and the code that reads it cannot drift apart.
ENTRY_SCHEMA: dict[str, tuple[tuple[type, ...], bool]] = {
    "description": ((str,), True),
    "aliases": ((list,), False),
    "architecture": ((str,), True),
    "model_kwargs": ((dict,), True),
    "input_size": ((list,), True),
    "patch_size": ((int,), True),
    "mean": ((list,), True),
    "std": ((list,), True),
    "interpolation": ((str,), True),
    "crop_pct": ((float, int), True),
    "crop_mode": ((str,), True),
    "source": ((dict,), True),
    "sha256": ((str, type(None)), True),
    "size_bytes": ((int, type(None)), True),
    "license": ((str,), True),
    "paper": ((dict, type(None)), True),
    "recipe": ((str,), True),
    "golden": ((dict, type(None)), True),
    # The authors' release file itself (source.release_url), checked before it is imported; null until pinned.
    "release_sha256": ((str, type(None)), False),
    "release_size_bytes": ((int, type(None)), False),
}
SOURCE_SCHEMA: dict[str, tuple[type, ...]] = {
    "hf_hub": (dict, type(None)),
    "package_file": (str, type(None)),
    "release_url": (str, type(None)),
    "release_note": (str, type(None)),
}
# Only in user manifest entries: the absolute path of the user's own weights file.
USER_SOURCE_SCHEMA: dict[str, tuple[type, ...]] = {"local_file": (str, type(None))}
HF_HUB_KEYS = ("repo_id", "filename", "revision")
# The "golden" field: [CLS] statistics of rsp_zoo.verify's fixed synthetic image (see verify.golden_stats).
GOLDEN_KEYS = ("image", "cls_mean", "cls_std", "cls_norm", "cls_head", "atol")

# ImageNet normalisation (paper Sec. 4), the one copy: the trainer normalises with it too.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Preprocessing of the RSP recipe (paper Sec. 4), used for weight files that carry no manifest entry.
DEFAULT_PREPROCESSING: dict[str, Any] = {
    "mean": list(IMAGENET_MEAN),
    "std": list(IMAGENET_STD),
    "interpolation": "bicubic",
    "crop_pct": 0.875,
    "crop_mode": "center",
}


class ManifestError(ValueError):
    """The manifest (or one entry of it) does not follow the schema."""


def check_name(name: Any, what: str = "model name") -> str:
    """``name`` if it may name a model (``NAME_RE``, no ".."); else ManifestError saying what a name may hold."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name) or ".." in name:
        raise ManifestError(
            f"{what} {name!r} is not allowed: use letters, digits, '_', '-', '+' and '.' (not first, no '..'), "
            "at most 128 characters"
        )
    return name


def validate_entry(name: str, entry: dict[str, Any], *, user: bool = False) -> None:
    """Raise ManifestError naming the first problem with one manifest entry (``user``: of the user manifest)."""
    check_name(name)
    if not isinstance(entry, dict):
        raise ManifestError(f"manifest entry {name!r} must be an object, got {type(entry).__name__}")
    for field, (types, required) in ENTRY_SCHEMA.items():
        if field not in entry:
            if required:
                raise ManifestError(f"manifest entry {name!r} lacks the required field {field!r}")
            continue
        if not isinstance(entry[field], types) or isinstance(entry[field], bool):
            allowed = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise ManifestError(f"manifest entry {name!r}: {field!r} must be {allowed}, got {entry[field]!r}")
    if not all(isinstance(a, str) and a for a in entry.get("aliases", [])):
        raise ManifestError(f"manifest entry {name!r}: aliases must be non-empty strings")
    for alias in entry.get("aliases", []):
        check_name(alias, f"manifest entry {name!r}: alias")
    unknown = set(entry) - set(ENTRY_SCHEMA)
    if unknown:
        raise ManifestError(f"manifest entry {name!r} has unknown fields {sorted(unknown)}")
    if not ARCHITECTURE_RE.fullmatch(entry["architecture"]):
        raise ManifestError(
            f"manifest entry {name!r}: architecture {entry['architecture']!r} is not a timm model name "
            "(lower-case letters, digits and '_', e.g. vit_small_patch16_224)"
        )
    problem = model_kwargs_problem(entry["model_kwargs"])
    if problem:
        raise ManifestError(f"manifest entry {name!r} {problem}")
    validate_preprocessing(name, entry)
    if entry["patch_size"] <= 0 or any(v % entry["patch_size"] for v in entry["input_size"][1:]):
        raise ManifestError(f"manifest entry {name!r}: input size must be a multiple of patch_size")
    sha = entry["sha256"]
    for sha_field, size_field in (("sha256", "size_bytes"), ("release_sha256", "release_size_bytes")):
        digest = entry.get(sha_field)
        if digest is not None and (len(digest) != 64 or not set(digest) <= _SHA256_CHARS):
            raise ManifestError(f"manifest entry {name!r}: {sha_field} is not 64 lower-case hex digits: {digest!r}")
        if (digest is None) != (entry.get(size_field) is None):
            raise ManifestError(f"manifest entry {name!r}: {sha_field} and {size_field} are known together or neither")
    source = entry["source"]
    for field, types in SOURCE_SCHEMA.items():
        if field not in source:
            raise ManifestError(f"manifest entry {name!r}: source lacks {field!r} (use null when there is none)")
        if not isinstance(source[field], types):
            raise ManifestError(f"manifest entry {name!r}: source.{field} has the wrong type")
    allowed = {**SOURCE_SCHEMA, **(USER_SOURCE_SCHEMA if user else {})}
    if set(source) - set(allowed):
        raise ManifestError(f"manifest entry {name!r}: unknown source fields {sorted(set(source) - set(allowed))}")
    local = source.get("local_file")
    if local is not None and (not isinstance(local, str) or not os.path.isabs(local) or sha is None):
        raise ManifestError(f"manifest entry {name!r}: source.local_file must be an absolute path, with its sha256")
    hub = source["hf_hub"]
    if hub is not None:
        missing = [k for k in HF_HUB_KEYS if not isinstance(hub.get(k), str) or not hub.get(k)]
        if missing:
            raise ManifestError(f"manifest entry {name!r}: source.hf_hub needs {missing} (a pinned revision)")
    if (hub is not None or source["package_file"] is not None or local is not None) and sha is None:
        raise ManifestError(f"manifest entry {name!r}: a hosted or shipped file needs its sha256 and size_bytes")
    _validate_golden(name, entry["golden"])


def validate_preprocessing(name: str, entry: Mapping[str, Any]) -> None:
    """Raise ManifestError naming the first bad preprocessing field of an entry (or of a Hub pretrained_cfg)."""
    where = f"manifest entry {name!r}"
    if entry["interpolation"] not in INTERPOLATIONS or entry["crop_mode"] not in CROP_MODES:
        raise ManifestError(
            f"{where}: interpolation must be one of {', '.join(INTERPOLATIONS)} and crop_mode one "
            f"of {', '.join(CROP_MODES)}; got {entry['interpolation']!r} and {entry['crop_mode']!r}"
        )
    if not is_number(entry["crop_pct"]) or not 0 < entry["crop_pct"] <= 1:
        raise ManifestError(f"{where}: crop_pct must be in (0, 1], got {entry['crop_pct']!r}")
    size = entry["input_size"]
    if not isinstance(size, (list, tuple)) or len(size) != 3 or not all(is_positive_int(v) for v in size):
        raise ManifestError(f"{where}: input_size must be [C, H, W] of positive ints")
    for field in ("mean", "std"):
        values = entry[field]
        if not isinstance(values, (list, tuple)) or len(values) != size[0] or not all(is_number(v) for v in values):
            raise ManifestError(f"{where}: {field} must hold one number per channel")
    if any(v <= 0 or v == float("inf") for v in entry["std"]):
        raise ManifestError(f"{where}: std must be positive and finite")


def _validate_golden(name: str, golden: dict[str, Any] | None) -> None:
    if golden is None:
        return
    missing = [k for k in GOLDEN_KEYS if k not in golden]
    if missing or set(golden) - set(GOLDEN_KEYS):
        raise ManifestError(f"manifest entry {name!r}: golden needs exactly the fields {list(GOLDEN_KEYS)}")
    head = golden["cls_head"] if isinstance(golden["cls_head"], list) else [None]
    numbers = [*(golden[k] for k in ("cls_mean", "cls_std", "cls_norm", "atol")), *head]
    if not isinstance(golden["image"], str) or not all(
        isinstance(v, (int, float)) and not isinstance(v, bool) for v in numbers
    ):
        raise ManifestError(f"manifest entry {name!r}: golden.image is a string, the other golden fields numbers")
    if not all(abs(v) < float("inf") for v in numbers) or not golden["atol"] > 0:  # NaN fails both comparisons
        raise ManifestError(f"manifest entry {name!r}: golden numbers must be finite, and its atol positive")


def validate_manifest(manifest: dict[str, Any], *, user: bool = False) -> None:
    """Validate a whole manifest: its version, every entry, and that names and aliases are unique.

    With ``user``, the user manifest: ``source.local_file`` is allowed, and no name or alias may be
    one of the package manifest's.
    """
    if (
        not isinstance(manifest, dict)
        or manifest.get("schema_version") != 1
        or not isinstance(manifest.get("models"), dict)
    ):
        raise ManifestError("manifest must be an object with schema_version 1 and a 'models' object")
    seen: dict[str, str] = {}
    if user:
        for name, entry in _package_models().items():
            seen.update({key: name for key in [name, *entry.get("aliases", [])]})
    for name, entry in manifest["models"].items():
        validate_entry(name, entry, user=user)
        for key in [name, *entry.get("aliases", [])]:
            if key in seen:
                where = (
                    " (a package model: user models may not shadow it)"
                    if user and seen[key] in _package_models()
                    else ""
                )
                raise ManifestError(f"model name or alias {key!r} is used by both {seen[key]!r} and {name!r}{where}")
            seen[key] = name


def manifest_path() -> Path:
    """The manifest in use: ``$RSP_ZOO_MANIFEST`` if set, else the one shipped in the package."""
    override = os.environ.get(MANIFEST_ENV)
    if override:
        return Path(override)
    return Path(str(resources.files("rsp_zoo").joinpath("weights_manifest.json")))


def cache_dir() -> Path:
    """The zoo's cache folder: ``$RSP_ZOO_HOME``, else ``$XDG_CACHE_HOME/rsp_zoo`` (``~/.cache/rsp_zoo``)."""
    override = os.environ.get(HOME_ENV)
    if override:
        return Path(override).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rsp_zoo"


def inside_cache(path: str | os.PathLike[str]) -> Path:
    """``path`` if it really lies in the cache, links followed; else CachePathError naming the link to remove.

    The zoo writes and deletes under ``cache_dir()`` only: a cache folder or file that is a link out of
    it (to another folder of the user's) is refused, never written or deleted through.
    """
    path, root = Path(path), os.path.realpath(cache_dir())
    real = os.path.realpath(path)
    if real == root or real.startswith(root.rstrip(os.sep) + os.sep):
        return path
    link = next((p for p in [path, *path.parents] if p.is_symlink()), path)
    target = f"a link to {os.readlink(link)}" if link.is_symlink() else "outside it"
    raise CachePathError(
        f"{link} in the zoo cache ({cache_dir()}) is {target}, which leads out of the cache: nothing is written "
        f"or deleted through it. Remove the link (or set ${HOME_ENV} to the folder you meant)"
    )


def user_manifest_path() -> Path:
    """The user's own models: ``cache_dir()/user_manifest.json`` (same schema; read after the package manifest)."""
    return cache_dir() / USER_MANIFEST


def _load_manifest(path: str, *, user: bool = False) -> dict[str, Any]:
    # Keyed on the file's size and mtime too, so an edited manifest is re-read (tests, `rsp-zoo import`).
    try:
        stat = os.stat(path)
    except FileNotFoundError as err:
        if user:
            return {"schema_version": 1, "models": {}}
        raise ManifestError(f"manifest {path} does not exist (check ${MANIFEST_ENV})") from err
    return _load_manifest_cached(path, stat.st_mtime_ns, stat.st_size, user)


@lru_cache(maxsize=8)
def _load_manifest_cached(path: str, mtime_ns: int, size: int, user: bool) -> dict[str, Any]:
    try:
        try:
            manifest = json.loads(Path(path).read_text())
        except FileNotFoundError as err:
            raise ManifestError(f"manifest {path} does not exist (check ${MANIFEST_ENV})") from err
        except (OSError, UnicodeDecodeError) as err:
            raise ManifestError(f"manifest {path} cannot be read ({err})") from None
        except json.JSONDecodeError as err:
            raise ManifestError(f"manifest {path} is not valid JSON: {err}") from None
        validate_manifest(manifest, user=user)
    except ManifestError as err:
        if user:
            raise ManifestError(f"user manifest {path}: {err}; fix or delete that file") from None
        raise
    return manifest


def manifest() -> dict[str, Any]:
    """The validated package manifest (a copy: callers may modify it)."""
    return copy.deepcopy(_load_manifest(str(manifest_path())))


def _package_models() -> dict[str, Any]:
    return _load_manifest(str(manifest_path()))["models"]


def user_manifest_problem() -> str | None:
    """Why the user manifest cannot be used (one line), or None when it reads (or there is none)."""
    try:
        _load_manifest(str(user_manifest_path()), user=True)
    except ManifestError as err:
        return " ".join(str(err).split())
    return None


_WARNED: set[str] = set()  # user-manifest problems already reported by this process


def _user_models() -> dict[str, Any]:
    # A broken user manifest hides none of the package's models: its own models are left out, with a warning.
    problem = user_manifest_problem()
    if problem is not None:
        if problem not in _WARNED:
            _WARNED.add(problem)
            warnings.warn(f"{problem} (its models are left out until then)", UserWarning, stacklevel=2)
        return {}
    return _load_manifest(str(user_manifest_path()), user=True)["models"]


def _models() -> dict[str, Any]:
    return {**_package_models(), **_user_models()}


def is_user_model(name: str) -> bool:
    """Whether a registry name (or alias) comes from the user manifest rather than the package's."""
    return resolve_name(name) in _user_models()


def add_user_model(entry: dict[str, Any]) -> Path:
    """Add (or replace) one of the user's own models in the user manifest, atomically.

    Args:
        entry: a manifest entry plus its ``name``; ``source.local_file`` names the absolute path of
            its weights file, with the file's ``sha256`` and ``size_bytes``.

    Returns:
        The user manifest's path.

    Raises:
        ManifestError: the entry is invalid, or its name or an alias is a package model's.
    """
    from rsp_zoo.data._fileio import atomic_write

    entry = copy.deepcopy(entry)
    name = check_name(entry.pop("name", None), "a user model's name")
    path = user_manifest_path()
    current = copy.deepcopy(_load_manifest(str(path), user=True))
    current["models"][name] = entry
    validate_manifest(current, user=True)
    return atomic_write(path, json.dumps(current, indent=2, sort_keys=True) + "\n")


def list_models() -> list[str]:
    """Names of every model in the registry, sorted."""
    return sorted(_models())


def resolve_name(name: str) -> str:
    """Map a model name or alias to its registry name; ValueError with close matches otherwise."""
    models = _models()
    if name in models:
        return name
    for canonical, entry in models.items():
        if name in entry.get("aliases", []):
            return canonical
    candidates = list(models) + [a for e in models.values() for a in e.get("aliases", [])]
    close = difflib.get_close_matches(name, candidates, n=3, cutoff=0.5)
    hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
    problem = user_manifest_problem()
    unread = f" The user's own models are not known: {problem}." if problem else ""
    raise ValueError(
        f"unknown model {name!r}.{hint} Known models: {', '.join(sorted(models))} (see `rsp-zoo list`).{unread}"
    )


def model_info(name: str) -> dict[str, Any]:
    """The manifest entry of a model (by name or alias), with its registry ``name`` added."""
    canonical = resolve_name(name)
    return {"name": canonical, **copy.deepcopy(_models()[canonical])}
