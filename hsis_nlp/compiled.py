"""Compiled CasADi functions: a sum of one SX term over many items, as C code.

.. math::

    F(b_1, \\dots, b_k, m_1, \\dots, m_l) = \\sum_{i=1}^{n} t(m_{1,i}, \\dots, m_{l,i},
    b_1, \\dots, b_k)

``t`` is a scalar SX Function; the *mapped* inputs ``m_j`` are ``n`` stacked
copies of its inputs (item ``i`` at offset ``i * size``), the *broadcast*
inputs ``b_j`` are the same for every item. CasADi generates the C code of
``t`` and of its reverse derivative; the loop over the items and its adjoint
(the seed times each item's adjoint, summed over the items for a broadcast
input) is a small C wrapper written here. The result is loaded with
``casadi.external``: a Function whose first derivative CasADi takes from the
library (``adj1_NAME``), so IPOPT and nlopt see the same expressions they
would see without compilation. (CasADi's own ``map`` with ``reduce_in``
copies a broadcast input once per item, and its ``mtimes`` of dense
matrices is a sparse loop: TUNING.md.)

Compiled libraries are cached in :func:`cache_dir` under the SHA-256 of the
C source, the CasADi version and the compiler command; a library is written
under a temporary name and moved into place, and a library whose recorded
checksum does not match, or that cannot be loaded (by CasADi, or by the caller's own
check: :func:`library`'s ``loads``), is compiled again.
The compiler is ``$HSIS_CC`` if set (empty or ``none``: never compile),
else ``cc`` or ``gcc`` on the PATH; without one, :func:`summed_map` returns
None and the caller evaluates the plain expression.
"""

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

from .output import cache_folder, file_sha256

#: compiler flags; -O1 measured as fast as -O2 here and compiles in half the time (TUNING.md)
CFLAGS = ("-O1", "-fPIC", "-shared")
#: seconds a compilation may take before it is abandoned (and the plain expression used)
COMPILE_TIMEOUT = 600.0


def cache_dir():
    """The folder compiled libraries are kept in.

    ``$HSIS_CACHE/compiled`` if that variable is set, else
    ``~/.cache/hsis_nlp/compiled``.

    Returns
    -------
    pathlib.Path
    """
    return cache_folder("compiled")


def compiler():
    """The C compiler command, or None when there is none (or ``HSIS_CC`` says none).

    Returns
    -------
    str or None
        A path to the compiler.
    """
    env = os.environ.get("HSIS_CC")
    if env is not None:
        env = env.strip()
        if not env or env.lower() in ("none", "0", "no", "off"):
            return None
        return shutil.which(env)
    for name in ("cc", "gcc"):
        found = shutil.which(name)
        if found:
            return found
    return None


class CompileError(RuntimeError):
    """The C compiler failed (its message is the error's text)."""


def _paths(name, source, cc, folder, flags):
    """The library and record paths of ``source`` built by ``cc`` with ``flags``, and the key."""
    folder = Path(folder) if folder is not None else cache_dir()
    key = hashlib.sha256("\n".join([
        source, f"casadi {ca.__version__}", cc, " ".join(flags)]).encode()).hexdigest()[:20]
    return folder / f"{name}-{key}.so", folder / f"{name}-{key}.json", key


def is_cached(name, source, cc=None, folder=None, flags=CFLAGS):
    """True when :func:`library` would find ``source``'s library in the cache (a file check:
    not whether it loads).

    Parameters
    ----------
    name, source, cc, folder, flags
        As for :func:`library`.

    Returns
    -------
    bool
    """
    cc = cc or compiler()
    if cc is None:
        return False
    so, record, _ = _paths(name, source, cc, folder, flags)
    return so.is_file() and record.is_file()


def library(name, source, functions, cc=None, folder=None, flags=CFLAGS, loads=None):
    """The path of a compiled shared library of ``source``, from the cache or compiled now.

    Parameters
    ----------
    name : str
        A short name for the file (the key is added to it).
    source : str
        The C source.
    functions : sequence of str
        Functions the library must export; a cached library that CasADi
        cannot load them from is compiled again.
    cc : str, optional
        Compiler command (default :func:`compiler`).
    folder : path, optional
        Default :func:`cache_dir`.
    flags : sequence of str
        Compiler flags (default :data:`CFLAGS`); part of the cache key.
    loads : callable, optional
        ``loads(path, functions)``: True when the library at ``path`` can be
        used (default: CasADi loads each of ``functions`` with
        ``casadi.external``).

    Returns
    -------
    (pathlib.Path, dict)
        The library and what happened: ``{"cached": bool, "seconds": float,
        "key": str, "compiler": str}``.

    Raises
    ------
    CompileError
        No compiler, or the compiler failed or timed out.
    """
    import time

    cc = cc or compiler()
    if cc is None:
        raise CompileError("no C compiler found (set HSIS_CC to one)")
    loads = loads or _loads
    so, record, key = _paths(name, source, cc, folder, flags)
    folder = so.parent
    info = {"cached": False, "seconds": 0.0, "key": key, "compiler": cc}
    if so.is_file() and record.is_file():
        try:
            meta = json.loads(record.read_text())
            if meta.get("sha256") == file_sha256(so) and loads(so, functions):
                info["cached"] = True
                return so, info
        except (OSError, ValueError):
            pass  # unreadable record: compile again
    folder.mkdir(parents=True, exist_ok=True)
    _remove_stale_builds(folder, name)
    t = time.perf_counter()
    tmpdir = tempfile.mkdtemp(prefix=f".{name}-", dir=folder)
    try:
        c_path = Path(tmpdir) / f"{name}.c"
        c_path.write_text(source)
        tmp_so = Path(tmpdir) / f"{name}.so"
        try:
            out = subprocess.run([cc, *flags, str(c_path), "-o", str(tmp_so), "-lm"],
                                 capture_output=True, text=True, timeout=COMPILE_TIMEOUT)
        except subprocess.TimeoutExpired as exc:
            raise CompileError(f"{cc} took more than {COMPILE_TIMEOUT:g} s") from exc
        except OSError as exc:
            raise CompileError(f"{cc} could not be run: {exc}") from exc
        if out.returncode != 0 or not tmp_so.is_file():
            raise CompileError(f"{cc} failed ({out.returncode}): {out.stderr.strip()[-2000:]}")
        digest = file_sha256(tmp_so)
        # the library first, then its record: a record always describes a whole library
        os.replace(tmp_so, so)
        tmp_record = Path(tmpdir) / "record.json"
        tmp_record.write_text(json.dumps({"sha256": digest, "casadi": ca.__version__,
                                          "compiler": cc, "flags": list(flags)}) + "\n")
        os.replace(tmp_record, record)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    if not loads(so, functions):
        raise CompileError(f"the compiled library {so} does not load")
    info["seconds"] = time.perf_counter() - t
    return so, info


def _remove_stale_builds(folder, name):
    """Remove build folders ``.NAME-*`` of this cache older than :data:`COMPILE_TIMEOUT`.

    A process stopped hard (a second Ctrl-C, SIGKILL) leaves its build folder
    behind; no build that old can still be running, as it would have been
    abandoned.
    """
    import time

    for d in Path(folder).glob(f".{name}-*"):
        try:
            if d.is_dir() and time.time() - d.stat().st_mtime > COMPILE_TIMEOUT:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass


def _loads(so, functions):
    try:
        for f in functions:
            ca.external(f, str(so))
    except RuntimeError:
        return False
    return True


def _dense_column(f, k, out=False):
    sp = f.sparsity_out(k) if out else f.sparsity_in(k)
    return sp.is_dense() and sp.size2() == 1


def summed_map_source(term, n, broadcast, name):
    """The C source of ``name`` = the sum of ``term`` over ``n`` items, and ``adj1_name``.

    Parameters
    ----------
    term : casadi.Function (SX)
        Scalar output; every input a dense column vector.
    n : int
        Number of items.
    broadcast : sequence of int
        Inputs of ``term`` that are the same for every item; the others are mapped.
    name : str
        The C name of the summed function.

    Returns
    -------
    str
        C source. The summed function's inputs are the broadcast inputs
        (in their order), then the mapped ones, each mapped input ``n`` times
        its size long (item ``i`` at ``i * size``).
    """
    n = int(n)
    k_in = term.n_in()
    if term.n_out() != 1 or term.numel_out(0) != 1:
        raise ValueError("summed_map_source: the term must have one scalar output")
    if not all(_dense_column(term, k) for k in range(k_in)):
        raise ValueError("summed_map_source: every input of the term must be a dense column")
    broadcast = [int(b) for b in broadcast]
    mapped = [k for k in range(k_in) if k not in broadcast]
    order = broadcast + mapped  # the summed function's inputs, as term inputs
    size = [term.numel_in(k) for k in range(k_in)]
    adj = term.reverse(1)
    # the reverse function takes (inputs, out, adj_out); out has no non-zeros when unused
    if adj.nnz_in(k_in) != 0:
        raise ValueError("summed_map_source: the term's reverse derivative reads its output")
    tname, aname = f"{name}_term", f"adj1_{name}_term"
    cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    # CasADi names the generated C functions after the Functions
    t_named = _renamed(term, tname)
    a_named = _renamed(adj, aname)
    cg.add(t_named)
    cg.add(a_named)
    generated = cg.dump()
    sz = {
        "t_iw": t_named.sz_iw(), "t_w": t_named.sz_w(), "t_arg": t_named.sz_arg(),
        "t_res": t_named.sz_res(),
        "a_iw": a_named.sz_iw(), "a_w": a_named.sz_w(), "a_arg": a_named.sz_arg(),
        "a_res": a_named.sz_res(),
    }
    return generated + _wrapper(name, tname, aname, n, order, mapped, size, sz)


def _renamed(f, new):
    """The same function under another name (SX functions: a copy, no call overhead)."""
    if f.is_a("SXFunction"):
        ins = f.sx_in()
        return ca.Function(new, ins, f.call(ins), f.name_in(), f.name_out())
    ins = f.mx_in()
    return ca.Function(new, ins, f.call(ins), f.name_in(), f.name_out())


def _sparsity_literal(rows):
    return f"{{{rows}, 1, 1}}"


def _wrapper(name, tname, aname, n, order, mapped, size, sz):
    """The C loop over the items and its adjoint (the term and its adjoint are generated)."""
    k_in = len(order)
    n_arg = max(sz["t_arg"], sz["a_arg"], 2 * k_in + 2)
    n_res = max(sz["t_res"], sz["a_res"], k_in)
    total = {k: (size[k] * n if k in mapped else size[k]) for k in range(k_in)}
    adj_tmp = sum(size[k] for k in range(k_in))
    lines = [
        "",
        f"/* {name}: the sum over {n} items of {tname} (written by hsis_nlp.compiled) */",
        f"#define HSIS_N {n}",
    ]
    for j, k in enumerate(order):
        lines.append(f"static const casadi_int {name}_sp{j}[3] = {_sparsity_literal(total[k])};")
    lines.append(f"static const casadi_int {name}_sp_scalar[3] = {{1, 1, 1}};")
    lines.append(f"static const casadi_int {name}_sp_empty[4] = {{1, 1, 0, 0}};")
    # forward: f = sum_i term(...)
    lines += [
        f"CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res, "
        "casadi_int* iw, casadi_real* w, int mem) {",
        f"  const casadi_real* a[{n_arg}]; casadi_real* r[{n_res}];",
        "  casadi_real s = 0, e = 0; casadi_int i;",
        f"  for (i = 0; i < {n_arg}; ++i) a[i] = 0;",
        f"  for (i = 0; i < {n_res}; ++i) r[i] = 0;",
        "  r[0] = &e;",
        "  for (i = 0; i < HSIS_N; ++i) {",
    ]
    for j, k in enumerate(order):
        if k in mapped:
            lines.append(f"    a[{k}] = arg[{j}] ? arg[{j}] + i * {size[k]} : 0;")
        else:
            lines.append(f"    a[{k}] = arg[{j}];")
    lines += [
        f"    if ({tname}(a, r, iw, w, 0)) return 1;",
        "    s += e;",
        "  }",
        "  if (res[0]) res[0][0] = s;",
        "  return 0;",
        "}",
    ]
    # reverse: inputs (the k_in inputs, out [empty], seed), outputs the k_in adjoints
    lines += [
        f"CASADI_SYMBOL_EXPORT int adj1_{name}(const casadi_real** arg, casadi_real** res, "
        "casadi_int* iw, casadi_real* w, int mem) {",
        f"  const casadi_real* a[{n_arg}]; casadi_real* r[{n_res}];",
        f"  casadi_real* tmp = w + {sz['a_w']}; casadi_real* t;",
        "  casadi_int i, j;",
        f"  for (i = 0; i < {n_arg}; ++i) a[i] = 0;",
        f"  for (i = 0; i < {n_res}; ++i) r[i] = 0;",
        f"  a[{k_in}] = 0; a[{k_in + 1}] = arg[{k_in + 1}];",
    ]
    for j, k in enumerate(order):
        if k not in mapped:
            lines.append(f"  if (res[{j}]) for (j = 0; j < {size[k]}; ++j) res[{j}][j] = 0;")
    lines.append("  for (i = 0; i < HSIS_N; ++i) {")
    lines.append("    t = tmp;")
    for j, k in enumerate(order):
        if k in mapped:
            lines.append(f"    a[{k}] = arg[{j}] ? arg[{j}] + i * {size[k]} : 0;")
            lines.append(f"    r[{k}] = res[{j}] ? res[{j}] + i * {size[k]} : 0;")
        else:
            lines.append(f"    a[{k}] = arg[{j}];")
            lines.append(f"    r[{k}] = res[{j}] ? t : 0; t += {size[k]};")
    lines.append(f"    if ({aname}(a, r, iw, w, 0)) return 1;")
    lines.append("    t = tmp;")
    for j, k in enumerate(order):
        if k not in mapped:
            lines.append(f"    if (res[{j}]) for (j = 0; j < {size[k]}; ++j) res[{j}][j] += t[j];")
            lines.append(f"    t += {size[k]};")
    lines += ["  }", "  return 0;", "}"]
    # the metadata CasADi's external reads
    for fn, n_in, n_out in ((name, k_in, 1), (f"adj1_{name}", k_in + 2, k_in)):
        lines += [
            f"CASADI_SYMBOL_EXPORT int {fn}_checkout(void) {{ return 0; }}",
            f"CASADI_SYMBOL_EXPORT void {fn}_release(int mem) {{ }}",
            f"CASADI_SYMBOL_EXPORT void {fn}_incref(void) {{ }}",
            f"CASADI_SYMBOL_EXPORT void {fn}_decref(void) {{ }}",
            f"CASADI_SYMBOL_EXPORT casadi_int {fn}_n_in(void) {{ return {n_in}; }}",
            f"CASADI_SYMBOL_EXPORT casadi_int {fn}_n_out(void) {{ return {n_out}; }}",
            f"CASADI_SYMBOL_EXPORT casadi_real {fn}_default_in(casadi_int i) {{ return 0; }}",
        ]
    names_in = [f"i{j}" for j in range(k_in)]
    lines += _switch(f"const char* {name}_name_in", names_in, '"{}"')
    lines += _switch(f"const char* {name}_name_out", ["o0"], '"{}"')
    lines += _switch(f"const char* adj1_{name}_name_in", names_in + ["out_o0", "adj_o0"], '"{}"')
    lines += _switch(f"const char* adj1_{name}_name_out", [f"adj_{s}" for s in names_in], '"{}"')
    sp_in = [f"{name}_sp{j}" for j in range(k_in)]
    lines += _switch(f"const casadi_int* {name}_sparsity_in", sp_in, "{}")
    lines += _switch(f"const casadi_int* {name}_sparsity_out", [f"{name}_sp_scalar"], "{}")
    lines += _switch(f"const casadi_int* adj1_{name}_sparsity_in",
                     sp_in + [f"{name}_sp_empty", f"{name}_sp_scalar"], "{}")
    lines += _switch(f"const casadi_int* adj1_{name}_sparsity_out", sp_in, "{}")
    for fn, w_extra, s in ((name, 0, "t"), (f"adj1_{name}", adj_tmp, "a")):
        lines += [
            f"CASADI_SYMBOL_EXPORT int {fn}_work(casadi_int *sz_arg, casadi_int* sz_res, "
            "casadi_int *sz_iw, casadi_int *sz_w) {",
            f"  if (sz_arg) *sz_arg = {2 * k_in + 2};",
            f"  if (sz_res) *sz_res = {k_in};",
            f"  if (sz_iw) *sz_iw = {sz[s + '_iw']};",
            f"  if (sz_w) *sz_w = {sz[s + '_w'] + w_extra};",
            "  return 0;",
            "}",
        ]
    return "\n".join(lines) + "\n"


def _switch(signature, values, fmt):
    out = [f"CASADI_SYMBOL_EXPORT {signature}(casadi_int i) {{", "  switch (i) {"]
    for j, v in enumerate(values):
        out.append(f"    case {j}: return {fmt.format(v)};")
    out += ["    default: return 0;", "  }", "}"]
    return out


def summed_map(term, n, broadcast, name):
    """``sum_i term(...)`` over ``n`` items as a compiled CasADi Function (see the module).

    Parameters
    ----------
    term : casadi.Function (SX)
        Scalar output, dense column inputs.
    n : int
    broadcast : sequence of int
        Inputs the same for every item.
    name : str

    Returns
    -------
    (casadi.Function or None, dict)
        The external Function (inputs: the broadcast ones, then the mapped
        ones stacked) and a description: ``{"evaluation": "compiled" |
        "plain", "reason": ..., "cached": ..., "seconds": ..., "key": ...}``.
        None (``"plain"``) when no compiler is found or compiling failed;
        ``reason`` says why.
    """
    cc = compiler()
    if cc is None:
        return None, {"evaluation": "plain",
                      "reason": "no C compiler found (cc or gcc on the PATH, or HSIS_CC)"}
    source = summed_map_source(term, n, broadcast, name)
    try:
        so, info = library(name, source, [name, f"adj1_{name}"], cc=cc)
    except (CompileError, OSError) as exc:
        return None, {"evaluation": "plain", "reason": f"compiling failed: {exc}"}
    return ca.external(name, str(so)), {"evaluation": "compiled", "library": str(so), **info}
