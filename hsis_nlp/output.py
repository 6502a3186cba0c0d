"""Where hsis writes: output paths checked before the work, files written
atomically, and nothing overwritten or deleted that hsis did not write.

Every output folder gets a small record, ``.hsis-written.json``, of the
files hsis wrote there (relative path -> SHA-256 of the bytes written). A
file already in the folder may be replaced only when the record lists it
with the same contents: a file of the user's, or one the user changed since,
is refused with an :class:`~hsis_nlp.errors.OutputError` that names it. A
folder that holds an input file is never an output folder. Nothing is ever
deleted but files hsis wrote itself (stale ones it replaces).

Use::

    from hsis_nlp.output import OutputDir

    out = OutputDir("OUT", arg="-o", inputs=[rest_path, *pose_paths])  # checks now
    out.check(["rig.npz", "report.json", "poses/0001.obj"])  # before the work
    ...                                                       # the work
    with out.batch() as b:                                    # all files or none
        save_rig(b.path("rig.npz"), rig)      # a temporary path with the same suffix
        b.write_text("report.json", text)
        b.write_bytes("rig.glb", data)
        with b.open("notes.txt", "w") as f:
            f.write("...")
    # the files move into place together when the block ends; on an exception
    # (Ctrl-C included) the temporary files are removed and OUT is unchanged

One file (``hsis solve --out result.json``): :func:`check_output_file`
before the work, :func:`write_output_file` after. A library writer that
takes a path writes it atomically with :func:`atomic_open`.
"""

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path

from .errors import OutputError

#: the record of the files hsis wrote in a folder
RECORD = ".hsis-written.json"
_RECORD_FORMAT = "hsis_nlp.written"


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


def cache_folder(name):
    """A folder for caches, outside any repository: ``$HSIS_CACHE/NAME`` if set, else
    ``~/.cache/hsis_nlp/NAME``.

    Returns
    -------
    pathlib.Path
    """
    env = os.environ.get("HSIS_CACHE")
    base = Path(env).expanduser() if env else Path.home() / ".cache" / "hsis_nlp"
    return base / name


def file_sha256(path):
    """SHA-256 hex digest of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _existing_ancestor(path):
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe(folder, arg, target):
    """Raise OutputError unless a file can be created (and removed) in ``folder``."""
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=".hsis-probe-")
    except OSError as exc:
        raise OutputError(
            f"{arg} {target}: cannot write in {folder} ({exc.strerror or exc}); "
            "choose a folder you can write to"
        ) from None
    os.close(fd)
    os.unlink(tmp)


def check_folder(path, arg="output folder"):
    """Check, without writing anything, that ``path`` is or can be made a writable folder.

    Parameters
    ----------
    path : str or os.PathLike
    arg : str
        The argument that named it (for the message), e.g. ``"-o"``.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    OutputError
        ``path`` is a file, a part of it is a file, or its nearest existing
        folder cannot be written in, or ``path`` is empty.
    """
    if not str(path).strip():
        raise OutputError(f"{arg}: got an empty name; give a folder (it is made if missing), "
                          "e.g. out")
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise OutputError(
            f"{arg} {p}: is a file, not a folder; give a folder name (it is made if "
            "missing) or move the file away"
        )
    anc = _existing_ancestor(p)
    if not anc.is_dir():
        raise OutputError(
            f"{arg} {p}: {anc} is a file, so the folder cannot be made; choose another path"
        )
    _probe(anc, arg, p)
    return p


def _plain_name(name):
    """True for a relative file name without ``..``, ``.`` or an empty part (POSIX form)."""
    parts = name.split("/")
    # a backslash separates folders only where the system says so (on POSIX it is a
    # letter of a name, and hsis writes such pose file names)
    windows = "\\" in (os.sep, os.altsep)
    return bool(name) and not name.startswith("/") and not (windows and "\\" in name) and all(
        p not in ("", ".", "..") for p in parts)


def _holds(path, digest):
    """True if the file ``path`` has the content of ``digest`` (a record entry: a sha256,
    or a list of them, any of which counts; None: no entry)."""
    if digest is None or not path.is_file():
        return False
    try:
        return file_sha256(path) in (digest if isinstance(digest, list) else [digest])
    except OSError:
        return False


def _under(name, entries):
    """True if the relative ``name`` is one of ``entries`` or in one of those folders."""
    return any(name == e or name.startswith(e + "/")
               for e in (Path(e).as_posix().rstrip("/") for e in entries))


def _same_file(a, b):
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


class OutputDir:
    """An output folder: checked when made, written in batches, never losing a user's file.

    Parameters
    ----------
    path : str or os.PathLike
        The folder; made (with its parents) when the first batch is written.
    arg : str
        The argument that named it, for messages (``"-o"``, ``"--save-problems"``).
    inputs : sequence of path, optional
        The command's input files: none may be overwritten, and no folder
        that holds one is written into.

    Raises
    ------
    OutputError
        At once, when ``path`` cannot be an output folder (see :func:`check_folder`)
        or holds an input file.
    """

    def __init__(self, path, arg="output folder", inputs=()):
        self.path = check_folder(path, arg)
        self.arg = arg
        self.inputs = [Path(p) for p in inputs]
        self._check_no_inputs_in(self.path)

    # -- the record ---------------------------------------------------------

    def _record_path(self):
        return self.path / RECORD

    def record(self):
        """The record: ``{relative path: sha256}`` of the files hsis wrote here.

        While a batch replaces files, a file's entry is the list of its new and
        old digests (either content is hsis's): a run stopped in between, or
        by a full disk, leaves a record that still holds.
        """
        try:
            data = json.loads(self._record_path().read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return {}
        files = data.get("files") if isinstance(data, dict) else None
        if not isinstance(files, dict):
            return {}
        # only plain relative names below this folder: an entry such as
        # "poses/../../x" (a record edited by hand) owns nothing
        return {str(k): [str(d) for d in v] if isinstance(v, list) else str(v)
                for k, v in files.items() if _plain_name(str(k))}

    def _inside(self, name):
        """True if ``name``'s folder is really below this folder (no symlinked sub-folder
        leads out of it)."""
        try:
            return (self.path / name).parent.resolve().is_relative_to(self.path.resolve())
        except OSError:
            return False

    def owns(self, name):
        """True if ``name`` (relative) is a file hsis wrote here and nobody changed since."""
        return _holds(self.path / name, self.record().get(Path(name).as_posix()))

    def _write_record(self, files):
        text = json.dumps({"format": _RECORD_FORMAT, "format_version": 1,
                           "note": "files hsis_nlp wrote in this folder (path: sha256); "
                                   "hsis replaces only these",
                           "files": dict(sorted(files.items()))}, indent=1) + "\n"
        with atomic_open(self._record_path(), "w") as f:
            f.write(text)

    # -- checks -------------------------------------------------------------

    def _check_no_inputs_in(self, folder):
        for inp in self.inputs:
            if folder.is_dir() and _same_file(inp.parent if str(inp.parent) else ".", folder):
                raise OutputError(
                    f"{self.arg} {self.path}: {folder} holds the input {inp}; an input folder "
                    "is never an output folder (hsis would mix its files with yours): choose "
                    f"another folder, e.g. {self.path / 'hsis-out'}"
                )

    def check(self, names):
        """Check that every file ``names`` (relative to the folder) may be written.

        Parameters
        ----------
        names : iterable of str
            Relative file paths, ``"rig.npz"``, ``"poses/0001.obj"``.

        Raises
        ------
        OutputError
            A name is an existing folder, passes through a file, is an input,
            lies in a folder that holds an input, or is an existing file hsis
            did not write (or that was changed since).
        """
        record = self.record()
        for name in names:
            rel = Path(name)
            if rel.is_absolute() or ".." in rel.parts or not rel.parts:
                raise OutputError(f"{self.arg}: {name!r} is not a plain relative file name")
            target = self.path / rel
            for parent in list(rel.parents)[:-1]:
                d = self.path / parent
                if d.exists() and not d.is_dir():
                    raise OutputError(
                        f"{self.arg} {self.path}: {d} is a file, but hsis writes a folder "
                        "there; move the file away or choose another folder"
                    )
            self._check_no_inputs_in(target.parent)
            if any(_same_file(target, inp) for inp in self.inputs):
                raise OutputError(f"{self.arg} {self.path}: {target} is an input; choose "
                                  "another folder")
            if target.is_dir():
                raise OutputError(
                    f"{self.arg} {self.path}: {target} is a folder, but hsis writes a file "
                    "there; move it away or choose another folder"
                )
            if target.exists() or target.is_symlink():
                if target.is_symlink() or not _holds(target, record.get(rel.as_posix())):
                    raise OutputError(
                        f"{self.arg} {self.path}: {target} already exists and was not written "
                        "by hsis (or was changed since); hsis never overwrites a file it did "
                        "not write: move it away or choose another folder"
                    )

    # -- writing ------------------------------------------------------------

    @contextlib.contextmanager
    def batch(self, replace_stale=()):
        """Write several files that appear together when the block ends.

        Parameters
        ----------
        replace_stale : iterable of str
            Sub-folders (``"poses"``) and file names (``"rig.glb"``) whose
            files from an earlier run of hsis, not written again in this
            batch, are removed (only files the record lists, unchanged).

        Yields
        ------
        Batch
            ``path(name)``, ``write_text(name, text)``, ``write_bytes(name, data)``,
            ``open(name, mode)``.
        """
        b = Batch(self)
        done = False
        try:
            yield b
            self.check(b.staged)
            self.path.mkdir(parents=True, exist_ok=True)
            files = self.record()
            new = {name: file_sha256(tmp) for name, tmp in b.staged.items()}
            stale = [n for n in files if n not in b.staged and _under(n, replace_stale)
                     and not any(_same_file(self.path / n, i) for i in self.inputs)]
            # first the record that takes both the old and the new content of each file
            # replaced: a full disk fails here, before any file is replaced, and a stop
            # between the replacements below leaves every file still hsis's
            self._write_record({**files, **{
                name: [d] + ([] if name not in files else
                             files[name] if isinstance(files[name], list) else [files[name]])
                for name, d in new.items()}})
            for name, tmp in b.staged.items():
                os.chmod(tmp, _FILE_MODE)
                os.replace(tmp, self.path / name)
            for name in stale:
                if not self._inside(name):  # through a symlinked folder: left, still listed
                    continue
                if _holds(self.path / name, files[name]):  # unchanged since: hsis's
                    os.unlink(self.path / name)
                del files[name]
            self._write_record({**files, **new})
            done = True
        finally:
            for tmp in b.staged.values():
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
            if not done:  # an error or Ctrl-C: no empty folder of this run's stays either
                b.remove_made_folders()

    def adopt(self, names):
        """Add files a library writer just wrote here (after :meth:`check`) to the record."""
        files = self.record()
        for name in names:
            rel = Path(name)
            if rel.is_absolute():
                rel = rel.relative_to(self.path.absolute() if self.path.is_absolute() else
                                      self.path.resolve())
            files[rel.as_posix()] = file_sha256(self.path / rel)
        self._write_record(files)


class Batch:
    """Files being written into an :class:`OutputDir` (see :meth:`OutputDir.batch`)."""

    def __init__(self, out):
        self.out = out
        self.staged = {}
        self.made = []  # folders this batch created, parents first

    def _make_folder(self, folder):
        missing = []
        f = folder
        while not f.exists():
            missing.append(f)
            f = f.parent
        folder.mkdir(parents=True, exist_ok=True)
        self.made += reversed(missing)

    def remove_made_folders(self):
        """Remove the folders this batch created that are empty again (after a failure)."""
        for folder in reversed(self.made):
            with contextlib.suppress(OSError):  # not empty, or gone: left as it is
                folder.rmdir()

    def path(self, name):
        """A temporary path for ``name`` (same folder, same suffix) to hand to a writer."""
        rel = Path(name).as_posix()
        if rel in self.staged:
            return Path(self.staged[rel])
        self.out.check([rel])
        final = self.out.path / rel
        self._make_folder(final.parent)
        fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.",
                                   suffix=".tmp" + final.suffix)
        os.close(fd)
        self.staged[rel] = tmp
        return Path(tmp)

    @contextlib.contextmanager
    def open(self, name, mode="w"):
        """Open the temporary file of ``name`` for writing (``"w"`` text UTF-8, ``"wb"``)."""
        p = self.path(name)
        if "b" in mode:
            f = open(p, "wb")
        else:
            f = open(p, "w", encoding="utf-8", newline="\n")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())

    def write_text(self, name, text):
        with self.open(name, "w") as f:
            f.write(text)

    def write_bytes(self, name, data):
        with self.open(name, "wb") as f:
            f.write(data)


@contextlib.contextmanager
def atomic_open(path, mode="w", error=OutputError):
    """Open a temporary file beside ``path``; move it onto ``path`` when the block ends.

    On any exception (Ctrl-C included) the temporary file is removed and
    ``path`` is untouched. The folder must exist. This checks no ownership:
    the caller named the path (command-line outputs go through :class:`OutputDir`).

    Parameters
    ----------
    path : str or os.PathLike
    mode : str
        ``"w"`` (text, UTF-8, ``\\n`` line ends) or ``"wb"``.
    error : type
        The HsisError subclass raised for a missing or unwritable folder.
    """
    path = Path(path)
    folder = path.parent
    if not folder.is_dir():
        raise error(
            f"{path}: the folder {folder} does not exist; create it first or "
            "choose another output path"
        )
    if path.is_dir():
        raise error(f"{path}: is a folder; give a file name")
    try:
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as exc:
        raise error(f"{path}: cannot write in {folder} ({exc.strerror or exc})") from None
    try:
        if "b" in mode:
            f = os.fdopen(fd, "wb")
        else:
            f = os.fdopen(fd, "w", encoding="utf-8", newline="\n")
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_output_file(path, arg="output file", inputs=()):
    """Check, before the work, that the single file ``path`` may be written.

    The file's folder is an :class:`OutputDir` (so an existing file is
    replaced only if hsis wrote it); the folder may hold inputs.

    Returns
    -------
    OutputDir
        The folder, for :func:`write_output_file`.
    """
    if not str(path).strip():
        raise OutputError(f"{arg}: got an empty name; give a file name, e.g. result.json")
    p = Path(path)
    if p.is_dir() or str(path).endswith(("/", os.sep)):
        raise OutputError(f"{arg} {p}: is a folder; give a file name, e.g. {p / 'result.json'}")
    parent = p.parent if str(p.parent) else Path(".")
    out = OutputDir(parent, arg)  # no inputs: a single file may sit beside them
    if any(_same_file(p, i) for i in inputs):
        raise OutputError(f"{arg} {p}: is an input; choose another file name")
    try:
        out.check([p.name])
    except OutputError as exc:
        raise OutputError(str(exc).replace(f"{arg} {parent}: ", f"{arg} ", 1)) from None
    return out


def write_output_file(path, text, arg="output file"):
    """Write one text file atomically (checked as by :func:`check_output_file`)."""
    p = Path(path)
    out = check_output_file(p, arg)
    with out.batch() as b:
        b.write_text(p.name, text)
    return p
