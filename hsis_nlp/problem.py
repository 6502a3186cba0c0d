"""Problem: a CasADi NLP built once by a stage builder, solver-agnostic.

.. math::

    \\min_x f(x; p) \\quad \\text{s.t.} \\quad lbg \\le g(x; p) \\le ubg,
    \\quad lbx \\le x \\le ubx

A Problem holds the symbols, the bounds, the initial point, the parameter
value and the named blocks of ``x``. It evaluates its own objective and
constraint violation, so that every back-end's Result is judged the same way.
It knows nothing of solvers.
"""

from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .bilinear import principal_basis, principal_coordinates_of_rank, principal_rank
from .errors import ProblemError


@dataclass
class Block:
    """A named slice of the decision vector, reshaped column-major like CasADi."""

    start: int
    stop: int
    shape: tuple

    def take(self, x):
        """The block's values of ``x`` with ``shape`` (column-major, as CasADi)."""
        return np.asarray(x)[self.start:self.stop].reshape(self.shape, order="F")


@dataclass
class BilinearLSQ:
    """Structure of a closest-flat problem, for the alternating back-end.

    .. math:: E(W) = \\sum_i \\min_{z_i} \\| V_i W [1; z_i] - y_i \\|^2,
              \\quad W = [p, B]

    Attributes
    ----------
    vb : (N, 4) float array
        Homogeneous rest positions (``V_i = I_{3P} (x) vb_i^T``).
    Y : (N, 3P) float array
        Stacked deformed positions.
    n_handles : int
        H (W is (12P, H)).
    chart : object
        The problem's chart: ``chart.to_W(x)`` -> (12P, H), ``chart.to_x(W)`` -> (n,).
    """

    vb: np.ndarray
    Y: np.ndarray
    n_handles: int
    chart: object
    _principal: dict = field(default_factory=dict, repr=False, compare=False)

    def principal_coordinates(self, max_tail):
        """:func:`~hsis_nlp.bilinear.principal_coordinates` of ``Y`` (or None) with at
        least H directions. ``Y^T Y``'s eigenvectors are computed once and kept, and so is
        the last reduction (the back-ends and their ALS start ask for the same rank)."""
        if "basis" not in self._principal:
            self._principal["basis"] = principal_basis(self.Y)
        basis = self._principal["basis"]
        r = principal_rank(basis[0], max_tail, self.n_handles)
        if r >= self.Y.shape[1]:
            self._principal["last"] = None
            return None
        last = self._principal.get("last")
        if last is None or last.U.shape[1] != r:
            last = self._principal["last"] = principal_coordinates_of_rank(self.Y, basis, r)
        return last

    @property
    def last_principal(self):
        """The last reduction :meth:`principal_coordinates` returned (None before one,
        or when the last call found nothing to drop)."""
        return self._principal.get("last")

    def to_W(self, x):
        """``[p, B]`` (12P, H) of a point ``x`` (n,) of the problem."""
        return self.chart.to_W(x)

    def to_x(self, W):
        """The point (n,) of the flat ``[p, B]`` (12P, H)."""
        return self.chart.to_x(W)


@dataclass
class MvesPairs:
    """Structure of an MVES problem on (point, facet) pairs, for the barrier back-end.

    ``x = vec(At)`` (column-major, H x H) with ``At = [[A, b], [-1^T A, 1 - 1^T b]]``;
    the constraints are ``w_ih = (At [z_i; 1])_h >= 0`` for the pairs with
    ``facets[i, h]`` (point-major), then ``1^T At = e_H^T``.

    Attributes
    ----------
    z : (N, k) float array
        Points, k = H - 1.
    facets : (N, H) bool array
        Which pairs are constrained.
    """

    z: np.ndarray
    facets: np.ndarray

    @property
    def n_handles(self):
        """int: H = k + 1."""
        return self.z.shape[1] + 1

    def simplex(self, x):
        """``(A (k, k), b (k,))`` of a point ``x`` (H*H,) of the problem."""
        H = self.n_handles
        At = np.asarray(x, dtype=float).reshape(H, H, order="F")
        return At[:-1, :-1], At[:-1, -1]


@dataclass
class Problem:
    """A stage's NLP.

    Parameters
    ----------
    stage : str
        ``"closest_flat"``, ``"mves"``, ``"weights"`` ...
    x : casadi.MX or casadi.SX, (n, 1)
        Decision vector.
    f : casadi expression, scalar, or callable
        Objective; or a function of no arguments that builds it, called on
        first use of ``problem.f`` (the closest flat's mapped objective is
        slow to build and unused by the alternating back-end, TUNING.md).
    g : casadi expression, (m, 1)
        Constraints (may be empty).
    lbx, ubx : (n,) float arrays
    lbg, ubg : (m,) float arrays
    x0 : (n,) float array
        Initial point.
    p : casadi symbol, (k, 1), optional
        Parameters; ``p_value`` (k,) their numeric value.
    blocks : dict of str to Block
    inputs : dict of str to ndarray
        The builder's input arrays (what a problem file stores).
    options : dict
        The builder's options (JSON-ready).
    metrics : callable, optional
        ``metrics(x) -> dict`` of stage-defined quality numbers (E_RMS ...).
    hess_lag : casadi.Function or callable, optional
        Exact Hessian of the Lagrangian, ``(x, p, lam_f, lam_g) -> upper
        triangle``, for stages where CasADi's own would be slow to build
        (or cannot be built: a compiled objective has first derivatives
        only); or a function of no arguments that builds it, called on first
        use of :meth:`hessian_of_lagrangian` (``hess_lag`` is None until then).
    numeric_f : callable, optional
        ``x -> f(x)`` in numpy, the same objective as ``f`` (see
        :meth:`evaluate`).
    numeric_g : callable, optional
        ``x -> g(x)`` (m,) in numpy, the same constraints as ``g`` (see
        :meth:`constraints`). ``g`` itself may then be a function of no
        arguments that builds the expression on first use (``lbg`` gives
        ``m`` until then): a back-end that never asks for it does not pay
        for it.
    structure : BilinearLSQ or MvesPairs, optional
        The problem's special form, for the back-ends that use one (each
        back-end's ``accepts(problem)`` says which it needs).
    recommended_options : dict of str to dict, optional
        Options this problem recommends to back-ends, by back-end name (or
        full solver name, ``"nlopt:LD_SLSQP"``): ``{"ipopt":
        {"hessian_approximation": "limited-memory"}}``.
        :func:`hsis_nlp.backends.solve` applies them under the caller's own
        options (an option the caller sets wins) and records the ones it
        applied in ``Result.recommended_options``. Set by the stage builder
        (so a problem file written before this existed, rebuilt by it, gets
        them too); default none.
    callbacks : list
        Python objects the expressions call (CasADi Callbacks), kept alive
        with the problem.
    manifest, reference, source : dict, dict, str
        Set by :func:`hsis_nlp.problem_file.load_problem`: the file's
        manifest, its reference values (or None) and the manifest's path.
    solver_cache : dict
        Back-ends' per-problem caches (IPOPT's built solvers).
    evaluation : dict, optional
        How the CasADi objective is evaluated, set when it is built by a
        stage that compiles it (``{"evaluation": "compiled" | "plain",
        "reason": ...}``; :func:`hsis_nlp.compiled.summed_map`).
    """

    stage: str
    x: object
    f: object
    g: object
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    x0: np.ndarray
    p: object = None
    p_value: np.ndarray = None
    blocks: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)
    options: dict = field(default_factory=dict)
    metrics: object = None
    name: str = ""
    hess_lag: object = None
    numeric_f: object = None
    numeric_g: object = None
    structure: object = None
    callbacks: list = field(default_factory=list)
    manifest: dict = None
    reference: dict = None
    source: str = None
    solver_cache: dict = field(default_factory=dict)
    evaluation: dict = None
    recommended_options: dict = None

    def __post_init__(self):
        sym = type(self.x)
        self.recommended_options = check_recommended(self.recommended_options or {},
                                                     "Problem.recommended_options")
        if self.p is None:
            self.p = sym.sym("p", 0, 1)
            self.p_value = np.zeros(0)
        if callable(self.g) and not isinstance(self.g, (ca.MX, ca.SX, ca.DM)):
            # built on first use (see __getattr__); m from lbg until then
            if self.numeric_g is None:
                raise ProblemError("Problem.g: a builder needs numeric_g (the constraints "
                                   "without the expression)")
            self._g_builder, self._m_lazy = self.g, int(np.asarray(self.lbg).size)
            del self.g
        elif self.g is None or (hasattr(self.g, "numel") and self.g.numel() == 0):
            self.g = sym(0, 1)
        n, m = self.n, self.m
        self.lbx = _vec(self.lbx, n, "lbx", -np.inf)
        self.ubx = _vec(self.ubx, n, "ubx", np.inf)
        self.lbg = _vec(self.lbg, m, "lbg", -np.inf)
        self.ubg = _vec(self.ubg, m, "ubg", np.inf)
        self.x0 = _vec(self.x0, n, "x0", 0.0)
        self.p_value = np.asarray(self.p_value, dtype=float).ravel()
        if self.p_value.size != self.p.numel():
            raise ProblemError(
                f"Problem.p_value: expected {self.p.numel()} values, got {self.p_value.size}"
            )
        if callable(self.f) and not isinstance(self.f, (ca.MX, ca.SX)):
            # built on first use (see __getattr__): a back-end that never asks for the
            # expression (the alternating one, with numeric_f) does not pay for it
            self._f_builder = self.f
            del self.f
        self._hess_lag_builder = None
        if self.hess_lag is not None and not isinstance(self.hess_lag, ca.Function):
            # built on first use by hessian_of_lagrangian()
            self._hess_lag_builder, self.hess_lag = self.hess_lag, None
        self._fun_cache = {}
        self._numeric_f_values = []  # (numeric_f, x bytes, value) of the last two points

    def __getattr__(self, name):
        # only called when normal lookup fails: the lazily built objective and function
        d = self.__dict__
        if name == "f" and "_f_builder" in d:
            self.f = d.pop("_f_builder")()
            return self.f
        if name == "g" and "_g_builder" in d:
            g = d.pop("_g_builder")()
            if int(g.numel()) != d["_m_lazy"]:
                raise ProblemError(f"Problem.g: the builder gave {int(g.numel())} constraints, "
                                   f"lbg has {d['_m_lazy']}")
            self.g = g
            return self.g
        if name == "_fg":
            self._fg = ca.Function("fg", [self.x, self.p], [self.f, self.g])
            return self._fg
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def hessian_of_lagrangian(self):
        """The ``hess_lag`` Function (built now if the stage gave a builder), or None."""
        if self.hess_lag is None and self._hess_lag_builder is not None:
            self.hess_lag, self._hess_lag_builder = self._hess_lag_builder(), None
        return self.hess_lag

    @property
    def n(self):
        """int: number of decision variables."""
        return int(self.x.numel())

    @property
    def m(self):
        """int: number of constraints."""
        if "_g_builder" in self.__dict__:
            return self._m_lazy
        return int(self.g.numel())

    @property
    def n_equalities(self):
        """int: constraints with lbg == ubg."""
        return int(np.sum(self.lbg == self.ubg))

    def nlp(self):
        """The ``{'x', 'p', 'f', 'g'}`` dict for ``casadi.nlpsol``."""
        return {"x": self.x, "p": self.p, "f": self.f, "g": self.g}

    def function(self, kind):
        """A CasADi Function of (x, p), built once per kind and cached.

        Parameters
        ----------
        kind : str
            ``"f"``, ``"g"``, ``"grad_f"`` (gradient, (n,1)) or ``"jac_g"`` ((m, n)),
            made by ``Function.factory`` from the same expressions the solvers see.
        """
        if kind not in self._fun_cache:
            base = ca.Function(
                "nlp", [self.x, self.p], [self.f, self.g], ["x", "p"], ["f", "g"]
            )
            name = {"f": "f", "g": "g", "grad_f": "grad:f:x", "jac_g": "jac:g:x"}.get(kind)
            if name is None:
                raise ProblemError(f"Problem.function: unknown kind {kind!r}")
            self._fun_cache[kind] = base.factory(kind, ["x", "p"], [name])
        return self._fun_cache[kind]

    def _check_x(self, x):
        x = np.asarray(x, dtype=float).ravel()
        if x.size != self.n:
            raise ProblemError(
                f"{self.stage}: x has {x.size} entries, the problem has {self.n} variables"
            )
        return x

    def evaluate(self, x):
        """Objective ``f(x; p)`` computed by the Problem (float; NaN stays NaN).

        A stage may set ``numeric_f`` (``x -> float``), a numpy evaluation of
        the same objective (tested against the symbolic one): the closest
        flat's mapped SX objective is far slower per call (TUNING.md). Its
        values at the last two points are kept (for the same ``numeric_f``),
        so the data it reads must not be changed in place.
        """
        x = self._check_x(x)
        if self.numeric_f is not None:
            # the last two points' values are kept (a solver's start and end are evaluated
            # again by the stage that reports them; a large flat's evaluation is a pass
            # over all the data)
            fn, key = self.numeric_f, x.tobytes()
            kept = self._numeric_f_values
            for kept_fn, kept_key, v in kept:
                if kept_fn is fn and kept_key == key:
                    return v
            v = float(fn(x))
            kept[:] = [*kept[-1:], (fn, key, v)]
            return v
        f, _ = self._fg(x, self.p_value)
        return float(f)

    def evaluate_symbolic(self, x):
        """Objective ``f(x; p)`` from the CasADi expression itself (float)."""
        f, _ = self._fg(self._check_x(x), self.p_value)
        return float(f)

    def constraints(self, x):
        """Constraint values ``g(x; p)``, (m,) float array (by ``numeric_g`` when given)."""
        if self.numeric_g is not None:
            return np.asarray(self.numeric_g(self._check_x(x)), dtype=float).ravel()
        _, g = self._fg(self._check_x(x), self.p_value)
        return np.asarray(g, dtype=float).ravel()

    def constraint_violation(self, x):
        """Max-norm of the violation of bounds and constraints at ``x`` (0 when feasible)."""
        x = self._check_x(x)
        g = self.constraints(x) if self.m else np.zeros(0)
        v = 0.0
        if self.n:
            v = max(v, float(np.max(np.maximum(self.lbx - x, 0.0), initial=0.0)))
            v = max(v, float(np.max(np.maximum(x - self.ubx, 0.0), initial=0.0)))
        if self.m:
            v = max(v, float(np.max(np.maximum(self.lbg - g, 0.0), initial=0.0)))
            v = max(v, float(np.max(np.maximum(g - self.ubg, 0.0), initial=0.0)))
        if not np.isfinite(g).all():
            return float("inf")
        return v

    def unpack(self, x):
        """Dict of named blocks of ``x``."""
        x = self._check_x(x)
        return {k: b.take(x) for k, b in self.blocks.items()}

    def stage_metrics(self, x):
        """Stage-defined quality numbers at ``x`` (empty dict if the stage has none)."""
        return dict(self.metrics(self._check_x(x))) if self.metrics else {}

    def describe(self):
        """One line: stage, sizes."""
        return (
            f"{self.stage} problem {self.name}: {self.n} variables, {self.m} constraints "
            f"({self.n_equalities} equalities)"
        )


def check_recommended(options, where):
    """``options`` checked as ``{solver name: {option: number, string or bool}}`` (a copy).

    Raises
    ------
    ProblemError
        Naming ``where``, the entry and what was found.
    """
    if not isinstance(options, dict):
        raise ProblemError(f"{where}: expected an object of solver name -> options, got "
                           f"{options!r:.80}")
    out = {}
    for solver, opts in options.items():
        if not isinstance(solver, str) or not isinstance(opts, dict):
            raise ProblemError(f"{where}: entry {solver!r} must map a solver name to an "
                               f"object of options, got {opts!r:.80}")
        for key, value in opts.items():
            if not isinstance(key, str) or not isinstance(value, (str, int, float, bool)):
                raise ProblemError(f"{where}: option {key!r} of {solver!r} must be a number, "
                                   f"a string or a boolean, got {value!r:.80}")
        out[solver] = dict(opts)
    return out


def _vec(v, n, name, default):
    if v is None:
        return np.full(n, default, dtype=float)
    v = np.asarray(v, dtype=float).ravel()
    if v.size == 1 and n != 1:
        v = np.full(n, float(v[0]))
    if v.size != n:
        raise ProblemError(f"Problem.{name}: expected {n} values, got {v.size}")
    return v
