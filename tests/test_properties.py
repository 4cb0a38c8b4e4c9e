"""Property suite over the public constructors (#14 "Beyond the list"): from a valid call,
hypothesis corrupts one argument (NaN or ±inf at a random place, a sign flip, a wrong,
transposed or empty shape, a huge magnitude, a non-numeric or wrong-typed value, a bad
count). The property: the constructor raises a ValueError or TypeError whose message
names the corrupted argument (never numpy's LinAlgError, an IndexError, a JAX error from
inside), or it returns a valid object (a finite model, a usable plant or controller).
Examples are bounded (``max_examples`` per constructor) so that the file runs in about a
minute."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jilmpc as jl

SETTINGS = settings(max_examples=15, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


@st.composite
def corrupt_array(draw, value):
    """A corrupted copy of the array-like ``value`` (or another type)."""
    v = np.array(value, dtype=np.float64)
    kind = draw(st.sampled_from(["nan", "inf", "-inf", "neg", "drop_row", "add_col", "transpose",
                                 "empty", "huge", "string", "none", "nested", "3d"]))
    if kind in ("nan", "inf", "-inf") and v.size:
        flat = v.ravel().copy()
        flat[draw(st.integers(0, v.size - 1))] = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf}[kind]
        return flat.reshape(v.shape)
    if kind == "neg":
        return -v - 1.0
    if kind == "drop_row" and v.ndim >= 1 and v.shape[0] > 1:
        return v[1:]
    if kind == "add_col":
        return np.concatenate([np.atleast_2d(v), np.ones((np.atleast_2d(v).shape[0], 1))], axis=1)
    if kind == "transpose" and v.ndim == 2:
        return v.T
    if kind == "huge":
        return v * 0.0 + 1e308
    if kind == "string":
        return "abc"
    if kind == "none":
        return None
    if kind == "nested":
        return [[1.0, 2.0], [3.0]]
    if kind == "3d":
        return np.ones((2, 2, 2))
    return np.zeros((0,) + v.shape[1:])


BAD_COUNTS = st.sampled_from([0, -3, 2.5, 3.0, True, "5", None, np.float64(4.0)])


def _names_argument(exc: Exception, name: str) -> bool:
    return re.search(rf"(?<![A-Za-z_]){re.escape(name)}(?![a-z_])", str(exc)) is not None


def check(build, name: str, accept, aliases=()):
    """build() must raise ValueError/TypeError naming ``name`` (or one of ``aliases``, the
    words a module uses for it), or give an object ``accept`` takes."""
    try:
        obj = build()
    except (ValueError, TypeError) as exc:
        assert not isinstance(exc, np.linalg.LinAlgError), f"{name}: raw LinAlgError {exc}"
        assert any(_names_argument(exc, n) for n in (name, *aliases)), \
            f"the error does not name {name!r}: {type(exc).__name__}: {exc}"
        return None
    accept(obj)
    return obj


def _finite_model(sys):
    for M in (sys.A, sys.B, sys.C):
        assert np.all(np.isfinite(np.asarray(M)))


A0 = [[0.8, 0.1], [0.0, 0.6]]
B0 = [[1.0], [0.5]]
C0 = [[1.0, 0.3]]


@SETTINGS
@given(st.data())
def test_statespace(data):
    args = dict(A=A0, B=B0, C=C0, dt=1.0)
    name = data.draw(st.sampled_from(["A", "B", "C", "dt"]))
    args[name] = (data.draw(st.sampled_from([0.0, -1.0, np.nan, np.inf, "x", None]))
                  if name == "dt" else data.draw(corrupt_array(args[name])))
    check(lambda: jl.StateSpace(**args), name, _finite_model)


@SETTINGS
@given(st.data())
def test_tf2ss(data):
    args = dict(num=[[[0.8]]], den=[[[15.0, 8.0, 1.0]]], dt=0.25)
    name = data.draw(st.sampled_from(["num", "den", "dt"]))
    if name == "dt":
        args[name] = data.draw(st.sampled_from([0.0, -0.25, np.nan, np.inf, "x"]))
    else:
        args[name] = data.draw(st.sampled_from([
            [[[np.nan]]], [[[np.inf, 1.0]]], [[[0.0, 0.0, 0.0]]], [[[]]], [], "abc", None,
            [[[1.0], [2.0]]], [[[-15.0, 8.0, 1.0]]], [[[1e308, 1e308]]], [[["a"]]]]))
    # tf2ss speaks of "transfer-function" coefficients and entries [i][j] of num/den
    check(lambda: jl.tf2ss(**args), name, _finite_model,
          aliases=("transfer-function", "entry", "transfer function") if name != "dt" else ())


@SETTINGS
@given(st.data())
def test_noise(data):
    args = dict(Qx=1e-2, Qu=1e-3, Rn=1e-2)
    name = data.draw(st.sampled_from(["Qx", "Qu", "Rn"]))
    args[name] = data.draw(st.sampled_from([-1.0, np.nan, np.inf, "x", [[1.0, 2.0], [3.0, 4.0]],
                                            [[1.0, 2.0], [2.0, 1.0]], [1.0, -1.0], np.ones((2, 2, 2))]))

    def accept(noise):
        jl.ILMPC(jl.StateSpace(A0, B0, C0), reference=np.ones((6, 1)), p=3, m=2, noise=noise)

    check(lambda: jl.Noise(**args), name, lambda n: None)
    # a Noise that was accepted must also design a Kalman gain or be refused there by name
    try:
        noise = jl.Noise(**args)
    except (ValueError, TypeError):
        return
    check(lambda: accept(noise), name, lambda _: None)


def _usable_plant(plant):
    ym, yt, d = jl.plants.open_loop(plant, jnp.zeros((plant.N, plant.n_u)), jax.random.key(0), 1)
    assert ym.shape == (plant.N + 1, plant.n_y)


@SETTINGS
@given(st.data())
def test_linear_plant(data):
    args = dict(sys=jl.StateSpace(A0, B0, C0), N=6, x0=[0.0, 0.0])
    name = data.draw(st.sampled_from(["N", "x0", "sys", "noise", "disturbances"]))
    if name == "N":
        args[name] = data.draw(BAD_COUNTS)
    elif name == "x0":
        args[name] = data.draw(corrupt_array(args[name]))
    elif name == "sys":
        args[name] = data.draw(st.sampled_from([None, "abc", (A0, B0), ([1.0], [1.0, np.nan], 1.0),
                                                ([1.0], [0.0], 1.0), np.eye(2)]))
    elif name == "noise":
        args[name] = data.draw(st.sampled_from(["abc", 1.0, {"Qx": 1.0}]))
    else:
        args[name] = data.draw(st.sampled_from(["abc", [1.0], (jl.Disturbance(1.0, at=9),),
                                                (jl.Disturbance(1.0, at=0, channel="state"),)]))
    # a transfer-function sys is refused by tf2ss in its words (num, den, the interval)
    check(lambda: jl.LinearPlant(**args), name, _usable_plant,
          aliases=("num", "den", "sampling interval", "transfer-function") if name == "sys" else ())


@SETTINGS
@given(st.data())
def test_map_and_ode_plant(data):
    ode = data.draw(st.booleans())
    cls = jl.ODEPlant if ode else jl.MapPlant
    fn = (lambda s, x, u, p: -x + u) if ode else (lambda t, x, u, p: 0.5 * x + u)
    args = dict(x0=[1.0], N=5, dt=0.5, n_u=1, u_offset=0.0, y_offset=0.0)
    name = data.draw(st.sampled_from(["x0", "N", "dt", "n_u", "u_offset", "y_offset", "output",
                                      "gate"] + (["max_steps", "rtol", "dt0"] if ode else [])))
    if name in ("N", "n_u", "max_steps"):
        args[name] = data.draw(BAD_COUNTS)
    elif name in ("dt", "rtol", "dt0"):
        args[name] = data.draw(st.sampled_from([0.0, -0.5, np.nan, "x", None if name == "dt" else -1.0]))
    elif name == "output":
        args[name] = data.draw(st.sampled_from(["abc", [[1.0, 2.0]], [[np.nan]], 3]))
    elif name == "gate":
        args[name] = data.draw(st.sampled_from(["abc", 1.0, lambda u, s: jnp.ones(3)]))
    else:
        args[name] = data.draw(corrupt_array(args[name]))
    check(lambda: cls(fn, **args), name, _usable_plant)


@SETTINGS
@given(st.data())
def test_disturbance(data):
    args = dict(signal=1.0, at=2, through=([0.2], [2.0, 1.0]), channel="output")
    name = data.draw(st.sampled_from(["signal", "at", "through", "channel", "batches", "direction"]))
    args[name] = data.draw(st.sampled_from({
        "signal": [np.nan, np.inf, "x", np.ones((2, 2, 2)), None],
        "at": [-1, 2.5, True, "x", None],
        "through": ["abc", ([np.nan], [1.0]), ([1.0], [0.0]), 3.0],
        "channel": ["inputs", 3, None],
        "batches": [-1, "x", 2.5, [1.5]],
        "direction": [[np.nan], "x", [1.0, 2.0, 3.0]],
    }[name]))

    def accept(d):
        _usable_plant(jl.LinearPlant(jl.StateSpace(A0, B0, C0), N=6, disturbances=(d,)))

    check(lambda: jl.Disturbance(**args), name, lambda d: None)
    try:
        d = jl.Disturbance(**args)
    except (ValueError, TypeError):
        return
    check(lambda: accept(d), name if name != "direction" else "direction", lambda _: None)


@SETTINGS
@given(st.data())
def test_stochastic_plant(data):
    args = dict(A=[[0.9]], B=[[1.0]], C=[[1.0]], Gamma=[[1.0]], Qw=0.01, Rv=1.5, N=5)
    name = data.draw(st.sampled_from(["A", "B", "C", "Gamma", "Qw", "Rv", "N"]))
    args[name] = data.draw(BAD_COUNTS if name == "N" else corrupt_array(args[name]))
    check(lambda: jl.stochastic_plant(**args), name, _usable_plant)


def _usable_controller(ctrl):
    runner = ctrl.prepare()
    assert runner is not None


@settings(max_examples=6, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_ilmpc(data):
    args = dict(reference=np.ones((6, 1)), p=3, m=2, Q=1.0, R=0.0, S=0.0, P=0.0, W=0.1, E=100.0,
                noise=jl.Noise(Qx=1e-2, Qu=1e-2, Rn=1e-2))
    name = data.draw(st.sampled_from(["reference", "p", "m", "Q", "R", "S", "P", "W", "E",
                                      "u_bounds", "du_bounds", "y_bounds", "N"]))
    if name in ("p", "m", "N"):
        args[name] = data.draw(BAD_COUNTS)
    elif name.endswith("_bounds"):
        args[name] = data.draw(st.sampled_from([(1.0, -1.0), (np.nan, 1.0), "x", (1.0,), 3.0,
                                                ([0.0, 1.0], 2.0)]))
    else:
        args[name] = data.draw(corrupt_array(args[name]))
    check(lambda: jl.ILMPC(jl.StateSpace(A0, B0, C0), **args), name, _usable_controller)


@SETTINGS
@given(st.data())
def test_ilc_controller(data):
    args = dict(law=jl.pid_law(Phi=0.5), reference=np.ones((6, 1)), n_u=1)
    name = data.draw(st.sampled_from(["law", "reference", "n_u", "u1"]))
    if name == "n_u":
        args[name] = data.draw(BAD_COUNTS)
    elif name == "law":
        args[name] = data.draw(st.sampled_from(["abc", None, 0.5, lambda e: e]))
    elif name == "u1":
        args[name] = data.draw(corrupt_array(np.zeros((6, 1))))
    else:
        args[name] = data.draw(corrupt_array(args[name]))
    # a reference of the wrong orientation is found by the law's shapes (it names n_u)
    check(lambda: jl.ILCController(**args), name, _usable_controller,
          aliases=("n_u",) if name == "reference" else ())


@SETTINGS
@given(st.data())
def test_ptp_ilc(data):
    args = dict(model=jl.StateSpace(A0, B0, C0), points=[[(3, 1.0), (6, 0.5)]], N=6, Q=1.0, S=0.0,
                P=0.1)
    name = data.draw(st.sampled_from(["points", "N", "Q", "S", "P", "u_bounds"]))
    if name == "N":
        args[name] = data.draw(BAD_COUNTS)
    elif name == "points":
        args[name] = data.draw(st.sampled_from([[[(9, 1.0)]], [[(3, np.nan)]], "abc", [[(2.5, 1.0)]],
                                                [], [[(-1, 1.0)]], [[(3, 1.0), (3, 2.0)]]]))
    elif name == "u_bounds":
        args[name] = data.draw(st.sampled_from([(1.0, -1.0), (np.nan, 1.0), "x"]))
    else:
        args[name] = data.draw(corrupt_array(args[name]))
    check(lambda: jl.ptp_ilc(**args), name, _usable_controller)


def test_check_helper_catches_a_raw_error():
    # the property itself can fail: a bare IndexError or an unnamed ValueError is caught
    with pytest.raises(IndexError):
        check(lambda: [][1], "x", lambda _: None)
    with pytest.raises(AssertionError, match="does not name"):
        check(lambda: (_ for _ in ()).throw(ValueError("bad shape")), "Q", lambda _: None)
