"""Inputs read strictly and outputs that never lose data, for the command line.

`text_stream` reads a text input (UTF-8, with or without a byte-order mark) and
names the file and line of an undecodable byte; `StrictDictReader` reads its CSV
rows refusing repeated header names and rows with more or fewer fields than the
header (a decimal comma, a missing value), naming the line.

Every file a subcommand writes goes through here:

- `output_file` checks an output file name before any work is done: not a
  folder, its folder exists, not one of the inputs, an extension the
  command can write;
- `atomic_file` writes under a temporary name beside the target and renames
  it when complete (a failure or an interrupt leaves the old file, or none);
- `staged_folder` does the same for output folders: everything is written
  into a hidden sibling folder and moved into place only when the command
  succeeded; a non-empty folder is refused unless ``overwrite``, and no
  file may replace an input.

Errors are `CLIError` (exit status 2) naming the option and the path.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["SIGMA_PX_RANGE", "SIGMA_PX_WORDS", "sigma_px_ok", "StrictDictReader", "check_misspelt_columns", "CLIError", "CommandFailed", "atomic_file", "atomic_path", "json_text", "output_file", "same_file",
           "staged_folder", "text_stream", "unique_names"]


class CLIError(Exception):
    """Bad input or usage: printed as one line without a traceback, exit status 2."""


class CommandFailed(Exception):
    """The computation failed on valid input (one line, exit status 1); nothing is written."""


SIGMA_PX_RANGE = (1e-6, 1e6)  # a measurement sigma outside this (pixels) is a typo, not a sigma


SIGMA_PX_WORDS = f"a number of pixels in {SIGMA_PX_RANGE[0]:g}..{SIGMA_PX_RANGE[1]:g}"


def sigma_px_ok(x) -> bool:
    """Whether ``x`` is a usable measurement sigma, pixels (finite, in `SIGMA_PX_RANGE`)."""
    return bool(np.isfinite(x) and SIGMA_PX_RANGE[0] <= x <= SIGMA_PX_RANGE[1])


def text_stream(path) -> io.StringIO:
    """The text of an input file (UTF-8; a byte-order mark is dropped) as a stream for `csv`.

    Raises
    ------
    CLIError
        The file cannot be read, or is not UTF-8 (naming the line and the byte).
    """
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise CLIError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise CLIError(f"{path}: line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x}); save the file as "
                       "UTF-8") from None
    return io.StringIO(text, newline=None)


class StrictDictReader(csv.DictReader):
    """`csv.DictReader` over a CSV input that refuses what the plain one lets pass silently.

    Parameters
    ----------
    f : iterable of str
        The rows (e.g. `text_stream`).
    path : str
        The file, named in the messages.

    Raises
    ------
    CLIError
        A header naming a column twice (the plain reader keeps the last); a row with more
        fields than the header (the plain reader drops them: a decimal comma shifts every
        value) or fewer (a missing value), naming the line and the counts; with ``known``, a
        column that is not read but looks like one that is (``sigma_pix``, ``Col_px``: a
        misspelt optional column would otherwise be ignored without a word).

    Other columns the command does not read (notes, names) are allowed.
    """

    def __init__(self, f, path, known=None):
        super().__init__(f)
        self.path = path
        names = self.fieldnames
        if names is not None:
            seen = set()
            for n in names:
                if n in seen:
                    raise CLIError(f"{path}: line 1: column `{n}` is named twice in the header")
                seen.add(n)
            if known is not None:
                check_misspelt_columns(path, names, known)

    def __next__(self):
        rec = super().__next__()
        if None in rec or any(v is None for v in rec.values()):
            n = len(rec.get(None) or ()) + sum(v is not None for k, v in rec.items() if k is not None)
            raise CLIError(f"{self.path}: line {self.line_num}: {n} field(s), the header has {len(self.fieldnames)} "
                           "(a decimal comma, a missing or an extra value?)")
        return rec


def check_misspelt_columns(path, fieldnames, known, *, where: str = "line 1: column", noun: str = "columns") -> None:
    """Refuse a header column that is not among ``known`` but close to one of them.

    ``where`` and ``noun`` name the thing in the message (a GeoJSON reader passes
    "property" and "properties").

    Close: the same name but for case, spaces or dashes, or a `difflib` ratio of at least
    0.8 to a known column the header does not have (``sigma_pix`` for ``sigma_px``,
    ``col_px1`` for ``col_px_1``).
    """
    import difflib

    known = list(dict.fromkeys(known))
    have = set(fieldnames)
    absent = [k for k in known if k not in have]

    def canon(s):
        return re.sub(r"[\s\-_]+", "_", s.strip().lower())

    for n in fieldnames:
        if n is None or n in known or re.fullmatch(r"(col|row|sigma)_px_[0-9]+", n):
            continue  # a numbered column of an image that was not given: its reader says so
        same = [k for k in absent if canon(k) == canon(n)]
        # a known column shortened (`sigma` for sigma_px, `col` for col_px) counts as close too
        short = [k for k in absent if len(canon(n)) >= 3 and canon(k).startswith(canon(n) + "_")]
        near = same or short or difflib.get_close_matches(n, absent, n=1, cutoff=0.8)
        if near:
            plain = [k for k in known if not re.search(r"_[0-9]+$", k)]
            numbered = sorted({re.sub(r"_[0-9]+$", "_k", k) for k in known if re.search(r"_[0-9]+$", k)})
            raise CLIError(f"{path}: {where} `{n}` is not read; did you mean `{near[0]}`? ({noun} read: "
                           f"{', '.join(plain + numbered)})")


def same_file(a, b) -> bool:
    """Whether paths ``a`` and ``b`` name the same file (existing or not)."""
    pa, pb = Path(a), Path(b)
    if pa.exists() and pb.exists():
        return os.path.samefile(pa, pb)
    return pa.resolve() == pb.resolve()


def output_file(path, *, inputs=(), suffixes=None, option: str = "--out", overwrite: bool = True) -> Path:
    """Check an output file name before any work is done.

    Parameters
    ----------
    path : str or Path
    inputs : iterable of str or Path
        The command's input files: the output must not be one of them.
    suffixes : iterable of str, optional
        Extensions (lower case, with the dot) the command writes; another is refused.
    option : str
        How the user gave ``path`` (named in the messages).
    overwrite : bool
        Whether an existing file may be replaced (never an input).

    Raises
    ------
    CLIError
        A folder, a missing folder, an input, an existing file without ``overwrite``, or an
        extension the command cannot write.
    """
    p = Path(path)
    if p.is_dir():
        raise CLIError(f"{option} {path}: is a folder; give a file name")
    if not p.parent.is_dir():
        raise CLIError(f"{option} {path}: folder {p.parent} does not exist")
    for src in inputs:
        if same_file(p, src):
            raise CLIError(f"{option} {path}: is the input {src}; refusing to write over an input")
    if p.exists() and not overwrite:
        raise CLIError(f"{option} {path}: the file exists; give --overwrite to replace it, or another name")
    if suffixes is not None:
        allowed = tuple(suffixes)
        if p.suffix.lower() not in allowed:
            raise CLIError(f"{option} {path}: cannot tell the format from the extension {p.suffix or '(none)'!r}; "
                           f"give one of {', '.join(allowed)}")
    return p


@contextlib.contextmanager
def atomic_path(path):
    """A temporary path beside ``path`` to write to; renamed to ``path`` on success.

    For writers that take a file name (``write_rpc_txt``, ``write_rpb``). On an exception the
    temporary file is removed and ``path`` is untouched.
    """
    p = Path(path)
    if p.is_symlink():  # replace the file the link names, and keep the link
        p = p.resolve()
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".part", dir=p.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private (0600); an output gets the usual mode
    try:
        yield Path(tmp)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_file(path, mode: str = "w", **kwargs):
    """Open ``path`` for writing under a temporary name beside it; renamed on success.

    Yields the open file; on an exception the temporary file is removed and ``path`` is untouched.
    """
    with atomic_path(path) as tmp, open(tmp, mode, **kwargs) as f:
        yield f


def unique_names(names) -> list[str]:
    """``names`` with repeats made distinct by a ``_<k>`` suffix (k = position in the list).

    ``["RPC", "RPC", "b"] -> ["RPC_0", "RPC_1", "b"]``: vendors name every image's file alike.
    """
    names = list(names)
    seen = {}
    for n in names:
        seen[n] = seen.get(n, 0) + 1
    out = [f"{n}_{k}" if seen[n] > 1 else n for k, n in enumerate(names)]
    taken = set()
    for k, n in enumerate(out):  # a suffixed name may equal another input's own (RPC_1 beside RPC, RPC)
        while n in taken:
            n += f"_{k}"
        out[k] = n
        taken.add(n)
    return out


@contextlib.contextmanager
def staged_folder(out, *, overwrite: bool = False, inputs=(), option: str = "--out"):
    """An output folder written in one step.

    Yields a hidden staging folder beside ``out``; when the block exits without an
    exception its files are moved into ``out`` (created; its parent must exist, as for
    output files), else the staging folder is removed and ``out`` is as it was.

    Raises
    ------
    CLIError
        ``out`` is a file; ``out`` is not empty and not ``overwrite``; a file would
        replace one of ``inputs``; the folder cannot be created.
    """
    if not str(out).strip():
        raise CLIError(f"{option} is empty: name the output folder")
    o = Path(out)
    if o.exists() and not o.is_dir():
        raise CLIError(f"{option} {out}: is a file, not a folder")
    if o.is_dir() and any(o.iterdir()) and not overwrite:
        raise CLIError(f"{option} {out}: folder is not empty; give --overwrite to write into it (files of the "
                       "same name are replaced, and those an earlier sensorgraph run wrote there removed) or name "
                       "another folder")
    if not o.parent.is_dir():
        raise CLIError(f"{option} {out}: folder {o.parent} does not exist")
    try:
        stage = Path(tempfile.mkdtemp(prefix=f".{o.name}.", suffix=".part", dir=o.parent))
    except OSError as exc:
        raise CLIError(f"{option} {out}: cannot create the folder: {exc.strerror or exc}") from None
    try:
        yield stage
        files = [p for p in stage.rglob("*") if not p.is_dir()]
        targets = [o / p.relative_to(stage) for p in files]
        for t in targets:
            for src in inputs:
                if same_file(t, src):
                    raise CLIError(f"{option} {out}: writing {t.name} would replace the input {src}")
        o.mkdir(exist_ok=True)
        for p, t in zip(files, targets):
            t.parent.mkdir(parents=True, exist_ok=True)
            os.replace(p, t)
        _replace_manifest(o, [str(p.relative_to(stage)) for p in files])
    finally:
        shutil.rmtree(stage, ignore_errors=True)


OUTPUT_MANIFEST = ".sensorgraph_outputs.json"
"""The list of files the last run wrote into an output folder: with ``--overwrite`` the files an
earlier run wrote and this one did not (a check-point figure of a run that had check points)
are removed, so the folder holds one run's outputs; other files are left alone."""


def _replace_manifest(folder: Path, written) -> None:
    m = folder / OUTPUT_MANIFEST
    try:
        old = json.loads(m.read_text(encoding="utf-8")) if m.is_file() else []
    except (OSError, ValueError):
        old = []
    keep = set(written)
    for rel in old if isinstance(old, list) else []:
        t = folder / str(rel)
        if str(rel) not in keep and t.is_file() and folder.resolve() in t.resolve().parents:
            t.unlink()
    m.write_text(json.dumps(sorted(keep), indent=1) + "\n", encoding="utf-8")


def _plain(x):
    """``x`` with numpy scalars/arrays as Python numbers/lists and non-finite floats as None."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):
        return _plain(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, Path):
        return str(x)
    return x


def json_text(obj, indent: int = 1) -> str:
    """Strict JSON (RFC 8259): NaN and infinities written as null, numpy values as numbers."""
    return json.dumps(_plain(obj), indent=indent, allow_nan=False)
