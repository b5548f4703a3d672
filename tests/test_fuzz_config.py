"""Property-based tests of the settings and the TOML loader: any input gives valid Settings or
one clear, one-line :class:`ConfigError` — never another exception, a crash or a hang.

Reproducible (``derandomize=True``); every example also runs under a 10-s alarm, so a hang
fails the test instead of stalling the suite.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import tempfile
from collections.abc import Iterator
from pathlib import Path

from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekstretch.cli import main
from ekstretch.config import (
    ConfigError,
    Settings,
    load_settings,
    parse_settings_toml,
    validate_for_run,
)

FUZZ = settings(derandomize=True, deadline=2000, database=None, max_examples=80,
                suppress_health_check=[HealthCheck.too_slow])

validate_for_run(load_settings())  # warm up (imports, field coefficients) outside deadlines


@contextlib.contextmanager
def alarm(seconds: float) -> Iterator[None]:
    """Raise TimeoutError in the main thread if the block runs longer than ``seconds``."""

    def _boom(signum, frame):  # noqa: ARG001
        raise TimeoutError(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, _boom)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _fields(model: type) -> dict[str, object]:
    """Section → {field: nested or None} of the settings tree (the real names)."""
    out: dict[str, object] = {}
    for name, info in model.model_fields.items():
        ann = info.annotation
        out[name] = _fields(ann) if isinstance(ann, type) and hasattr(ann, "model_fields") else None
    return out


TREE = _fields(Settings)
NAMES = sorted({k for sec in TREE.values() if isinstance(sec, dict) for k in sec}
               | set(TREE) | {"geometry", "electronics", "optics", "camera", "preset"})

FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e-9, 1e-6, 1e-3, 0.5, 1.0, 1.5, 2.0, 35e-3, 1e3, 1e9,
                     1e308, -1.0, -17900.0, math.nan, math.inf, -math.inf]),
)
SCALARS = st.one_of(
    FLOATS,
    st.integers(min_value=-(2**80), max_value=2**80),
    st.booleans(),
    st.text(max_size=12),
    st.none(),
)
VALUES = st.recursive(
    SCALARS,
    lambda inner: st.one_of(st.lists(inner, max_size=5),
                            st.dictionaries(st.sampled_from(NAMES) | st.text(max_size=6), inner,
                                            max_size=4)),
    max_leaves=12,
)


DEFAULTS = Settings().model_dump()


def _value_for(default: object) -> st.SearchStrategy:
    """Arbitrary values, or (more often) plausible ones near the field's default."""
    if isinstance(default, bool) or not isinstance(default, int | float):
        return VALUES
    d = float(default) or 1.0
    near = st.floats(min_value=-3 * abs(d), max_value=3 * abs(d)).map(
        (lambda v: round(v)) if isinstance(default, int) else (lambda v: v))
    scaled = st.sampled_from([0.0, 0.1, 0.5, 0.99, 1.0, 1.01, 2.0, 10.0, 30.0, 100.0, 1e3]).map(
        lambda f: type(default)(f * d) if isinstance(default, int) else f * d)
    return st.one_of(near, scaled, scaled, VALUES)


@st.composite
def near_valid_overrides(draw) -> dict:
    """Real section/field names with mostly plausible, sometimes arbitrary values: reaches
    the cross-field validators and the run check, not only the type checks."""
    out: dict = {}
    for _ in range(draw(st.integers(1, 4))):
        section = draw(st.sampled_from(sorted(TREE)))
        sub = TREE[section]
        if sub is None:
            out[section] = draw(_value_for(DEFAULTS[section]))
            continue
        name = draw(st.sampled_from(sorted(sub)))
        node = out.setdefault(section, {})
        if isinstance(sub[name], dict):
            leaf = draw(st.sampled_from(sorted(sub[name])))
            node.setdefault(name, {})[leaf] = draw(_value_for(DEFAULTS[section][name][leaf]))
        else:
            node[name] = draw(_value_for(DEFAULTS[section][name]))
    return out


def _check_outcome(fn, *args, **kwargs):
    """Run ``fn``: it returns, or raises ConfigError with a one-line printable message."""
    with alarm(10):
        try:
            return fn(*args, **kwargs)
        except ConfigError as exc:
            msg = str(exc)
            assert msg and "\n" not in msg and msg.isprintable(), repr(msg)
            return None


@FUZZ
@given(st.dictionaries(st.sampled_from(NAMES) | st.text(max_size=8), VALUES, max_size=6))
def test_arbitrary_nested_overrides(overrides) -> None:
    s = _check_outcome(load_settings, None, None, overrides)
    assert s is None or isinstance(s, Settings)


@FUZZ
@given(near_valid_overrides(), st.sampled_from(["bead190", "t4"]))
def test_real_fields_with_arbitrary_values(overrides, preset) -> None:
    if isinstance(overrides.get("device"), dict):
        overrides["device"].pop("geometry", None)  # a new geometry is a new field solve
    s = _check_outcome(load_settings, preset, None, overrides)
    if s is None:
        return
    # everything that loads is finite and passes (or is refused by) the run check
    for section in ("timing", "control"):
        for v in getattr(s, section).model_dump().values():
            assert not isinstance(v, float) or math.isfinite(v)
    _check_outcome(validate_for_run, s)


# TOML text built from the real names and hostile literals
LITERALS = st.sampled_from([
    "nan", "+nan", "-nan", "inf", "-inf", "+inf", "0", "-0.0", "1e308", "1e-320", "1e9",
    "0.001", "-17900.0", "true", '"x"', "'t4'", "[1, 2, 3, 4]", "[nan, inf]", "{a = 1}",
    "1979-05-27T07:32:00Z", "0x10", "9223372036854775807", '"\\u2028"', "[[[]]]",
])


@st.composite
def toml_text(draw) -> str:
    lines = []
    for _ in range(draw(st.integers(0, 8))):
        kind = draw(st.integers(0, 7))
        if kind == 0:
            section = draw(st.sampled_from(sorted(TREE)))
            sub = TREE[section]
            if isinstance(sub, dict) and draw(st.booleans()):
                nested = [k for k, v in sub.items() if isinstance(v, dict)]
                if nested:
                    section = f"{section}.{draw(st.sampled_from(nested))}"
            lines.append(f"[{section}]")
        elif kind == 1:
            lines.append(draw(st.text(max_size=20)))
        elif kind == 2:
            name = draw(LITERALS | st.sampled_from(['"t4"', '"bead800"']))
            lines.append(f"preset = {name}")
        else:
            value = draw(LITERALS | FLOATS.map(repr) | st.integers().map(str))
            lines.append(f"{draw(st.sampled_from(NAMES))} = {value}")
    return "\n".join(lines) + "\n"


@FUZZ
@given(toml_text())
def test_toml_built_from_real_names(text) -> None:
    _roundtrip_file(text.encode("utf-8", "surrogatepass"))


@FUZZ
@given(st.text(max_size=200))
def test_arbitrary_text_as_toml(text) -> None:
    _check_outcome(parse_settings_toml, text)
    _roundtrip_file(text.encode("utf-8", "surrogatepass"))


@FUZZ
@given(st.binary(max_size=300))
def test_arbitrary_bytes_as_a_settings_file(raw) -> None:
    _roundtrip_file(raw)


def _roundtrip_file(raw: bytes) -> None:
    fd, name = tempfile.mkstemp(suffix=".toml")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(raw)
        s = _check_outcome(load_settings, None, Path(name))
        assert s is None or isinstance(s, Settings)
    finally:
        os.unlink(name)


@settings(derandomize=True, deadline=4000, database=None, max_examples=40,
          suppress_health_check=[HealthCheck.too_slow])
@given(toml_text())
def test_config_show_on_fuzzed_files(text) -> None:
    """The command line: exit 0 with the settings, or exit 2 with one ``Error:`` line."""
    fd, name = tempfile.mkstemp(suffix=".toml")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(text.encode("utf-8", "surrogatepass"))
        with alarm(10):
            res = CliRunner().invoke(main, ["config", "show", "--config", name])
    finally:
        os.unlink(name)
    assert res.exception is None or isinstance(res.exception, SystemExit), res.exception
    if res.exit_code == 0:
        assert "[control]" in res.stdout
    else:
        assert res.exit_code == 2
        err = res.stderr.strip()
        assert err.startswith("Error: ") and "\n" not in err, err
