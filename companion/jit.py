"""Compiled kernels: ahead of time where a build of them is at hand, else numba's JIT with its cache.

``@njit(cache=True)`` here stands for numba's. With the kernels built ahead of time
(``python -m companion.jit build``, run by ``make setup`` when sources changed: numba's ``pycc`` compiles
every kernel of companion/ and sitl_mock/, with the argument types both programs call them
with, into the extension module ``companion/_kernels``), a decorated function is that
module's compiled export and numba is never imported: a process starts in a few hundred
milliseconds instead of spending about one second on numba's import and the loading of its
cache. The build is used only while it matches the sources and the CPU: it records the SHA-256 of
every file that defines kernels and of the CPU's feature flags (it is compiled for the host CPU),
and if any of them changed, or a new file defines kernels, every kernel falls back to numba's JIT
(``MSMC_JIT=1`` forces that too). A wheel built from a checkout with a current build carries it
(``setup.py``).

In JIT mode a function is ``numba.njit(cache=True)``; the first run of a fresh checkout
compiles (about 20 s) and caches in ``__pycache__``.
"""

from __future__ import annotations

import ast
import hashlib
import os
import sys
import sysconfig
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("companion", "sitl_mock")
MARKER = "from companion.jit import njit"
MODULE = "companion._kernels"              # the compiled exports
TABLES = "companion._kernels_tables"       # written beside it: sources, variants, argument kinds


def kernel_files() -> dict[str, str]:
    """Repository-relative path -> SHA-256 of every source file that defines kernels, and of this one (its
    ``_exercise`` decides which kernels get an export)."""
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).glob("*.py")):
            data = path.read_bytes()
            if MARKER.encode() in data or path == Path(__file__).resolve():
                out[f"{package}/{path.name}"] = hashlib.sha256(data).hexdigest()
    return out


def host_cpu() -> str:
    """SHA-256 of this CPU's feature flags (/proc/cpuinfo); "" where the system does not list them."""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            for line in cpuinfo:
                if line.startswith(("flags", "Features")):
                    return hashlib.sha256(line.split(":", 1)[1].strip().encode()).hexdigest()
    except OSError:
        pass
    return ""


def current_build(package_dir: Path | None = None) -> Path | None:
    """The compiled kernels' file in ``package_dir`` (default: this package's folder) if its tables match
    the sources and this CPU, else None; reads the tables as text (neither is imported)."""
    package_dir = package_dir or Path(__file__).resolve().parent
    module = package_dir / (MODULE.rsplit(".", 1)[1] + sysconfig.get_config_var("EXT_SUFFIX"))
    try:
        tree = ast.parse((package_dir / (TABLES.rsplit(".", 1)[1] + ".py")).read_text())
        tables = {node.targets[0].id: ast.literal_eval(node.value) for node in tree.body
                  if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name)}
    except (OSError, SyntaxError, ValueError):
        return None
    current = tables.get("SOURCES") == kernel_files() and tables.get("CPU") == host_cpu()
    return module if current and module.is_file() else None


def export_name(module: str, qualname: str, index: int) -> str:
    return f"{module.replace('.', '_')}__{qualname.replace('.', '_')}__{index}"


def _load_ahead_of_time():
    """(compiled module, its tables) if a build matches the sources and the CPU, else (None, None)."""
    if os.environ.get("MSMC_JIT") == "1" or current_build() is None:
        return None, None
    import importlib
    try:
        return importlib.import_module(MODULE), importlib.import_module(TABLES)
    except (ImportError, AttributeError, OSError):
        return None, None


_AOT, _TABLES = _load_ahead_of_time()
AHEAD_OF_TIME = _AOT is not None
_BUILDING = False                  # set by the build: every kernel is a numba dispatcher, recorded
_REGISTRY: list = []               # (module, qualname, dispatcher) while building
INLINED: set = set()               # with the build: code of kernels compiled only into other kernels


def _reject(name: str, args: tuple):
    got = ", ".join(f"{type(a).__name__}{getattr(a, 'shape', '')}:{getattr(a, 'dtype', '')}" for a in args)
    raise TypeError(f"{name}: the kernels built ahead of time take float64 arrays of the shapes and layouts the "
                    f"programs use, got ({got}); MSMC_JIT=1 runs numba's JIT, which takes any")


def _guarded(fn, variants: list, exports: list):
    """A Python function with ``fn``'s parameters that checks every array argument's dtype and ndim against
    a variant's (pycc's exports check nothing: a wrong dtype or ndim reads the wrong memory) and calls it.
    The exports take any layout (strided views included)."""
    import inspect
    import numpy as np

    params = list(inspect.signature(fn).parameters.values())
    names = [p.name for p in params]
    head = ", ".join(f"{p.name}={p.name}_default" if p.default is not inspect.Parameter.empty else p.name
                     for p in params)
    scope = {"_nd": np.ndarray, "_f8": np.float64, "_reject": _reject, "_name": fn.__qualname__}
    lines = [f"def {fn.__name__}({head}):"]
    for i, (variant, export) in enumerate(zip(variants, exports)):
        scope[f"_export{i}"] = export
        checks = []
        for name, spec in zip(names, variant):
            if spec[0] == "array":
                checks.append(f"type({name}) is _nd and {name}.dtype.type is _f8 and {name}.ndim == {spec[1]}")
                if len(spec) == 3:
                    checks.append(f"{name}.flags.{'c' if spec[2] == 'C' else 'f'}_contiguous")
        condition = " and ".join(checks) or "True"
        lines.append(f"    if {condition}:")
        lines.append(f"        return _export{i}({', '.join(names)})")
    lines.append(f"    _reject(_name, ({', '.join(names)}{',' if names else ''}))")
    for p in params:
        if p.default is not inspect.Parameter.empty:
            scope[f"{p.name}_default"] = p.default
    exec(compile("\n".join(lines) + "\n", f"<kernel {fn.__qualname__}>", "exec"), scope)  # noqa: S102
    wrapper = scope[fn.__name__]
    wrapper.__doc__, wrapper.__qualname__, wrapper.__module__ = fn.__doc__, fn.__qualname__, fn.__module__
    return wrapper


def njit(*args, **kwargs):
    """numba.njit(cache=True), or the function's ahead-of-time export (see the module docstring)."""
    def decorate(fn):
        if _AOT is not None:
            variants = _TABLES.VARIANTS.get(f"{fn.__module__}:{fn.__qualname__}", [])
            if not variants:
                INLINED.add(fn.__code__)
                return fn                    # only ever called from other kernels (compiled into them)
            exports = [getattr(_AOT, export_name(fn.__module__, fn.__qualname__, i)) for i in range(len(variants))]
            return _guarded(fn, variants, exports)
        import numba
        dispatcher = numba.njit(cache=True)(fn)
        if _BUILDING:
            _REGISTRY.append((fn.__module__, fn.__qualname__, dispatcher))
        return dispatcher
    if len(args) == 1 and callable(args[0]) and not kwargs:
        return decorate(args[0])
    return decorate


def _exercise() -> None:
    """Call every kernel with the argument types the companion, the mock and the tools use."""
    import numpy as np

    from companion import mrp
    from companion.controllers import companion_controller, make_controller
    from companion.control_step import ControlStep
    from companion.flight import FlightSequence
    from companion.mission import load_mission
    from companion.settings import load_settings
    from companion.system import AutopilotStatus, TimeSync
    from sitl_mock import control, inprocess, server
    from sitl_mock.disturbance import MODELS, Disturbance
    from sitl_mock.plant import Plant
    from sitl_mock.vehicle import load_vehicle

    mrp.warm_up()
    cfg, gains = load_settings()
    mission = load_mission("circle")
    for name in ("msmc", "cascade", "geometric"):
        step = ControlStep(companion_controller(name, gains), cfg, 100.0, TimeSync())
        step.warm_up(FlightSequence(mission, cfg, AutopilotStatus()))
    for vehicle_name in ("default", "paper"):
        vehicle = load_vehicle(vehicle_name)
        server.warm_up(vehicle)
        Disturbance("none", turbulence=1.0, seed=1, duration=1.0)           # the Dryden filters
        for model in MODELS:
            plant = Plant(vehicle, Disturbance(model))
            x = plant.initial_state((0.0, 0.0, -1.0))
            u = np.full(4, 0.5)
            plant.step(x, u, 1e-3), plant.acceleration(x, u), plant.disturbance.at(1.0), plant.wrench(x)
            plant.motor_step(x[13:17], u, 0.004)
            control.mix(0.5, np.zeros(3))
            for controller in ("msmc", "cascade", "geometric"):
                inprocess.fly(mission, make_controller(controller, vehicle=vehicle, mass=0.8 * vehicle.body.mass),
                              Plant(vehicle, Disturbance(model)), duration=0.05)


def build(out_dir: Path | None = None) -> Path:
    """Compile every kernel with the types ``_exercise`` calls it with; returns the module's path."""
    global _BUILDING
    if "companion.mrp" in sys.modules or AHEAD_OF_TIME:
        raise RuntimeError("build in a fresh process with MSMC_JIT=1 (kernels already loaded)")
    _BUILDING = True
    _exercise()
    from numba.pycc import CC
    from numba.core import types

    out_dir = out_dir or Path(__file__).resolve().parent
    cc = CC(MODULE.rsplit(".", 1)[1])
    cc.output_dir = str(out_dir)
    cc.target_cpu = "host"
    cc.verbose = False
    variants: dict[str, list] = {}
    for module, qualname, dispatcher in _REGISTRY:
        key = f"{module}:{qualname}"
        variants[key] = []
        for sig in list(dispatcher.signatures):
            spec = _python_call_spec(sig, types)
            if spec is None or spec in variants[key]:
                continue                    # a signature only a kernel can call (literals), or a duplicate
            # Any layout where the kernel compiles so (a strided view is read correctly), else the
            # layout of the call; the call-time guard checks dtype, ndim and, for the latter, contiguity.
            args = tuple(types.Array(t.dtype, t.ndim, "A") if isinstance(t, types.Array) else t for t in sig)
            try:
                dispatcher.compile(args)
            except Exception:  # numba's typing errors: e.g. reshape() of a non-contiguous array
                args = sig
                spec = [s if s[0] != "array" else ("array", s[1], t.layout) for s, t in zip(spec, sig)]
            cc.export(export_name(module, qualname, len(variants[key])), dispatcher.overloads[args].signature)(
                dispatcher.py_func)
            variants[key].append(spec)
    cc.compile()
    # The tables the loader reads, beside the compiled module.
    tables = out_dir / (TABLES.rsplit(".", 1)[1] + ".py")
    tables.write_text("# Written by `python -m companion.jit build`; read by companion.jit.\n"
                      f"SOURCES = {kernel_files()!r}\nCPU = {host_cpu()!r}\nVARIANTS = {variants!r}\n")
    return out_dir


def _python_call_spec(sig, types) -> list | None:
    """Argument specs of a signature Python can call with: ("array", ndim[, layout]) for float64 arrays,
    ("float",), ("int",), ("bool",); None if it has types only compiled code passes (literals, tuples)."""
    spec = []
    for t in sig:
        if isinstance(t, types.Array) and t.dtype == types.float64:
            spec.append(("array", t.ndim))
        elif isinstance(t, types.Boolean):
            spec.append(("bool",))
        elif isinstance(t, types.Literal):
            return None
        elif isinstance(t, types.Integer):
            spec.append(("int",))
        elif isinstance(t, types.Float):
            spec.append(("float",))
        else:
            return None
    return spec


def main(argv: list[str] | None = None) -> int:
    """``build``: compile the kernels; ``ensure``: only if the build is missing or stale."""
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] not in (["build"], ["ensure"]):
        print("usage: python -m companion.jit build|ensure", file=sys.stderr)
        return 2
    if argv[0] == "ensure" and AHEAD_OF_TIME:
        print("kernels built ahead of time: up to date")
        return 0
    os.environ["MSMC_JIT"] = "1"
    import companion.jit as jit          # the module the kernels import (this file runs as __main__)
    try:
        path = jit.build()
    except Exception as exc:  # no C compiler, a numba without pycc, ...: the JIT path still works
        print(f"companion.jit: kernels not built ahead of time ({type(exc).__name__}: {exc}); "
              f"numba's JIT will compile them on first use", file=sys.stderr)
        return 1
    print(f"kernels built ahead of time in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
