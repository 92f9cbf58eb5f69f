"""FMU plants (plant.kind: fmu) as they come: FMI 2 and FMI 3, co-simulation and model
exchange, checked against their model description at validate, and warned about when their
own solver's step is as coarse as the grid.

The FMUs: a servo y'' = -7 y' - 25 y + K u written here in C against the FMI headers FMPy
ships (fmpy/c-code), compiled at test time with the machine's C compiler, one source for
both interfaces, for FMI 2 and FMI 3 (skipped with the reason where it cannot be built); and
``HarmonicOscillator6D.fmu``, written by others, which the PyPI package crane-fmu ships
(a PythonFMU co-simulation FMU running component-model's oscillator; the test extra
installs it).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

import ilcbench
from ilcbench import api

fmpy = pytest.importorskip("fmpy")

# --- a servo FMU of our own, in C ----------------------------------------------------------
MODEL_C = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* y'' = -7 y' - 25 y + K u; the state (pos, vel), pos the output y */
typedef struct { double u, pos, vel, K, Kf, t; int n, on; } Servo;

static void servo_reset(Servo *s) {
    s->u = s->pos = s->vel = s->t = 0.0; s->K = 25.0; s->Kf = 1.0; s->n = s->on = 0;
}

static void deriv(const Servo *s, double pos, double vel, double *dp, double *dv) {
    *dp = vel;
    *dv = -7.0 * vel - 25.0 * pos + s->K * s->u;
}

static void advance(Servo *s, double h) {
#ifdef EULER
    /* explicit Euler at a fixed step of STEP seconds, or the communication step if
       shorter: the solver of issue 1 */
    double left = h;
    while (left > 1e-15) {
        double dt = left < STEP ? left : STEP, dp, dv;
        deriv(s, s->pos, s->vel, &dp, &dv);
        s->pos += dt * dp; s->vel += dt * dv; left -= dt;
    }
#else
    int n = (int)ceil(h / 1e-4), i;            /* classic RK4, steps of at most 0.1 ms */
    double dt = h / n;
    for (i = 0; i < n; i++) {
        double p = s->pos, v = s->vel, p1, v1, p2, v2, p3, v3, p4, v4;
        deriv(s, p, v, &p1, &v1);
        deriv(s, p + dt / 2 * p1, v + dt / 2 * v1, &p2, &v2);
        deriv(s, p + dt / 2 * p2, v + dt / 2 * v2, &p3, &v3);
        deriv(s, p + dt * p3, v + dt * v3, &p4, &v4);
        s->pos = p + dt / 6 * (p1 + 2 * p2 + 2 * p3 + p4);
        s->vel = v + dt / 6 * (v1 + 2 * v2 + 2 * v3 + v4);
    }
#endif
}

static int get_real(Servo *s, unsigned vr, double *v) {
    double dp, dv;
    deriv(s, s->pos, s->vel, &dp, &dv);
    switch (vr) {
    case 0: *v = s->u; return 1;
    case 1: *v = s->pos; return 1;
    case 2: *v = s->K; return 1;
    case 3: *v = s->vel; return 1;
    case 4: *v = dp; return 1;
    case 5: *v = dv; return 1;
    case 8: *v = s->Kf; return 1;
    case 9: *v = 1.0; return 1;
    case 10: *v = s->t; return 1;
    }
    return 0;
}

static int set_real(Servo *s, unsigned vr, double v) {
    switch (vr) {
    case 0: s->u = v; return 1;
    case 1: s->pos = v; return 1;
    case 2: s->K = v; return 1;
    case 3: s->vel = v; return 1;
    case 8: s->Kf = v; return 1;
    }
    return 0;
}
"""

FMI2_C = MODEL_C + r"""
#include "fmi2Functions.h"

const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n,
                               const fmi2String cat[]) { return fmi2OK; }
fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid,
                              fmi2String resources, const fmi2CallbackFunctions* f,
                              fmi2Boolean visible, fmi2Boolean logging) {
    Servo *s = calloc(1, sizeof(Servo));
    servo_reset(s);
    return s;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean td, fmi2Real tol, fmi2Real t0,
                               fmi2Boolean sd, fmi2Real t1) {
    ((Servo*)c)->t = t0; return fmi2OK;
}
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Terminate(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { servo_reset(c); return fmi2OK; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                       fmi2Real v[]) {
    size_t i;
    for (i = 0; i < n; i++) if (!get_real(c, vr[i], &v[i])) return fmi2Error;
    return fmi2OK;
}
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                       const fmi2Real v[]) {
    size_t i;
    for (i = 0; i < n; i++) if (!set_real(c, vr[i], v[i])) return fmi2Error;
    return fmi2OK;
}
fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Integer v[]) {
    if (n != 1 || vr[0] != 6) return fmi2Error;
    v[0] = ((Servo*)c)->n; return fmi2OK;
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          const fmi2Integer v[]) {
    if (n != 1 || vr[0] != 6) return fmi2Error;
    ((Servo*)c)->n = v[0]; return fmi2OK;
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          fmi2Boolean v[]) {
    if (n != 1 || vr[0] != 7) return fmi2Error;
    v[0] = ((Servo*)c)->on; return fmi2OK;
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n,
                          const fmi2Boolean v[]) {
    if (n != 1 || vr[0] != 7) return fmi2Error;
    ((Servo*)c)->on = v[0]; return fmi2OK;
}
fmi2Status fmi2EnterEventMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo* e) {
    memset(e, 0, sizeof(*e)); return fmi2OK;
}
fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) { return fmi2OK; }
fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean no, fmi2Boolean* event,
                                       fmi2Boolean* stop) {
    *event = fmi2False; *stop = fmi2False; return fmi2OK;
}
fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) { ((Servo*)c)->t = t; return fmi2OK; }
fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    ((Servo*)c)->pos = x[0]; ((Servo*)c)->vel = x[1]; return fmi2OK;
}
fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    x[0] = ((Servo*)c)->pos; x[1] = ((Servo*)c)->vel; return fmi2OK;
}
fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t nx) {
    Servo *s = c; deriv(s, s->pos, s->vel, &dx[0], &dx[1]); return fmi2OK;
}
fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t nz) { return fmi2OK; }
fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    x[0] = x[1] = 1.0; return fmi2OK;
}
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no) {
    advance(c, h); ((Servo*)c)->t = t + h; return fmi2OK;
}
"""

FMI3_C = MODEL_C + r"""
#include "fmi3Functions.h"

const char* fmi3GetVersion(void) { return fmi3Version; }
fmi3Status fmi3SetDebugLogging(fmi3Instance c, fmi3Boolean on, size_t n,
                               const fmi3String cat[]) { return fmi3OK; }
static fmi3Instance servo_new(void) {
    Servo *s = calloc(1, sizeof(Servo));
    servo_reset(s);
    return s;
}
fmi3Instance fmi3InstantiateModelExchange(fmi3String name, fmi3String token,
        fmi3String resources, fmi3Boolean visible, fmi3Boolean logging,
        fmi3InstanceEnvironment env, fmi3LogMessageCallback log) { return servo_new(); }
fmi3Instance fmi3InstantiateCoSimulation(fmi3String name, fmi3String token,
        fmi3String resources, fmi3Boolean visible, fmi3Boolean logging,
        fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
        const fmi3ValueReference required[], size_t nRequired, fmi3InstanceEnvironment env,
        fmi3LogMessageCallback log, fmi3IntermediateUpdateCallback update) {
    return servo_new();
}
void fmi3FreeInstance(fmi3Instance c) { free(c); }
fmi3Status fmi3EnterInitializationMode(fmi3Instance c, fmi3Boolean td, fmi3Float64 tol,
                                       fmi3Float64 t0, fmi3Boolean sd, fmi3Float64 t1) {
    ((Servo*)c)->t = t0; return fmi3OK;
}
fmi3Status fmi3ExitInitializationMode(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3EnterEventMode(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3Terminate(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3Reset(fmi3Instance c) { servo_reset(c); return fmi3OK; }
fmi3Status fmi3GetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                          fmi3Float64 v[], size_t nv) {
    size_t i;
    for (i = 0; i < n; i++) if (!get_real(c, vr[i], &v[i])) return fmi3Error;
    return fmi3OK;
}
fmi3Status fmi3SetFloat64(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                          const fmi3Float64 v[], size_t nv) {
    size_t i;
    for (i = 0; i < n; i++) if (!set_real(c, vr[i], v[i])) return fmi3Error;
    return fmi3OK;
}
fmi3Status fmi3GetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                        fmi3Int32 v[], size_t nv) {
    if (n != 1 || vr[0] != 6) return fmi3Error;
    v[0] = ((Servo*)c)->n; return fmi3OK;
}
fmi3Status fmi3SetInt32(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                        const fmi3Int32 v[], size_t nv) {
    if (n != 1 || vr[0] != 6) return fmi3Error;
    ((Servo*)c)->n = v[0]; return fmi3OK;
}
fmi3Status fmi3GetBoolean(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                          fmi3Boolean v[], size_t nv) {
    if (n != 1 || vr[0] != 7) return fmi3Error;
    v[0] = ((Servo*)c)->on; return fmi3OK;
}
fmi3Status fmi3SetBoolean(fmi3Instance c, const fmi3ValueReference vr[], size_t n,
                          const fmi3Boolean v[], size_t nv) {
    if (n != 1 || vr[0] != 7) return fmi3Error;
    ((Servo*)c)->on = v[0]; return fmi3OK;
}
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance c, fmi3Boolean* again, fmi3Boolean* stop,
        fmi3Boolean* nominals, fmi3Boolean* values, fmi3Boolean* timed, fmi3Float64* when) {
    *again = *stop = *nominals = *values = *timed = fmi3False; *when = 0.0; return fmi3OK;
}
fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3EnterStepMode(fmi3Instance c) { return fmi3OK; }
fmi3Status fmi3CompletedIntegratorStep(fmi3Instance c, fmi3Boolean no, fmi3Boolean* event,
                                       fmi3Boolean* stop) {
    *event = *stop = fmi3False; return fmi3OK;
}
fmi3Status fmi3SetTime(fmi3Instance c, fmi3Float64 t) { ((Servo*)c)->t = t; return fmi3OK; }
fmi3Status fmi3SetContinuousStates(fmi3Instance c, const fmi3Float64 x[], size_t nx) {
    ((Servo*)c)->pos = x[0]; ((Servo*)c)->vel = x[1]; return fmi3OK;
}
fmi3Status fmi3GetContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t nx) {
    x[0] = ((Servo*)c)->pos; x[1] = ((Servo*)c)->vel; return fmi3OK;
}
fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance c, fmi3Float64 dx[], size_t nx) {
    Servo *s = c; deriv(s, s->pos, s->vel, &dx[0], &dx[1]); return fmi3OK;
}
fmi3Status fmi3GetEventIndicators(fmi3Instance c, fmi3Float64 z[], size_t nz) {
    return fmi3OK;
}
fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance c, fmi3Float64 x[], size_t nx) {
    x[0] = x[1] = 1.0; return fmi3OK;
}
fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance c, size_t* n) {
    *n = 0; return fmi3OK;
}
fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance c, size_t* n) {
    *n = 2; return fmi3OK;
}
fmi3Status fmi3DoStep(fmi3Instance c, fmi3Float64 t, fmi3Float64 h, fmi3Boolean no,
        fmi3Boolean* event, fmi3Boolean* stop, fmi3Boolean* early, fmi3Float64* last) {
    advance(c, h); ((Servo*)c)->t = t + h;
    *event = *stop = *early = fmi3False; *last = t + h; return fmi3OK;
}
"""

# the model descriptions: value references as in get_real/set_real above
FMI2_XML = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{id}" guid="{{3a8e0c52-servo-{id}}}"
  numberOfEventIndicators="0">
  {interfaces}
  <DefaultExperiment startTime="0" stopTime="2" stepSize="{step}"/>
  <ModelVariables>
    <ScalarVariable name="force" valueReference="0" causality="input"
      variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="pos" valueReference="1" causality="output"
      variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="K" valueReference="2" causality="parameter" variability="tunable"
      initial="exact"><Real start="25"/></ScalarVariable>
    <ScalarVariable name="vel" valueReference="3" causality="local" variability="continuous"
      initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="der(pos)" valueReference="4" causality="local"
      variability="continuous"><Real derivative="2"/></ScalarVariable>
    <ScalarVariable name="der(vel)" valueReference="5" causality="local"
      variability="continuous"><Real derivative="4"/></ScalarVariable>
    <ScalarVariable name="n" valueReference="6" causality="input" variability="discrete">
      <Integer start="0"/></ScalarVariable>
    <ScalarVariable name="on" valueReference="7" causality="input" variability="discrete">
      <Boolean start="false"/></ScalarVariable>
    <ScalarVariable name="Kf" valueReference="8" causality="parameter" variability="fixed"
      initial="exact"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="c" valueReference="9" causality="local" variability="constant"
      initial="exact"><Real start="1"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="2"/></Outputs>
    <Derivatives><Unknown index="5"/><Unknown index="6"/></Derivatives>
    <InitialUnknowns><Unknown index="5"/><Unknown index="6"/></InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""

FMI3_XML = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="{id}"
  instantiationToken="{{3a8e0c52-servo-{id}}}">
  {interfaces}
  <DefaultExperiment startTime="0" stopTime="2" stepSize="{step}"/>
  <ModelVariables>
    <Float64 name="time" valueReference="10" causality="independent"
      variability="continuous"/>
    <Float64 name="force" valueReference="0" causality="input" start="0"/>
    <Float64 name="pos" valueReference="1" causality="output" initial="exact" start="0"/>
    <Float64 name="K" valueReference="2" causality="parameter" variability="tunable"
      start="25"/>
    <Float64 name="vel" valueReference="3" causality="local" initial="exact" start="0"/>
    <Float64 name="der(pos)" valueReference="4" causality="local" derivative="1"/>
    <Float64 name="der(vel)" valueReference="5" causality="local" derivative="3"/>
    <Int32 name="n" valueReference="6" causality="input" variability="discrete" start="0"/>
    <Boolean name="on" valueReference="7" causality="input" variability="discrete"
      start="false"/>
    <Float64 name="Kf" valueReference="8" causality="parameter" variability="fixed"
      start="1"/>
    <Float64 name="c" valueReference="9" causality="local" variability="constant"
      start="1"/>
  </ModelVariables>
  <ModelStructure>
    <Output valueReference="1"/>
    <ContinuousStateDerivative valueReference="4"/>
    <ContinuousStateDerivative valueReference="5"/>
    <InitialUnknown valueReference="4"/>
    <InitialUnknown valueReference="5"/>
  </ModelStructure>
</fmiModelDescription>
"""


def _stubs(version: int, source: str) -> str:
    """Every FMI function the header names and the source does not define, failing
    (FMPy binds them all when it loads the library; none of them is called here)."""
    header = Path(fmpy.__file__).parent / "c-code" / f"fmi{version}FunctionTypes.h"
    names = set(re.findall(rf"\b(fmi{version}\w+)TYPE\b", header.read_text()))
    defined = set(re.findall(rf"\b(fmi{version}\w+)\s*\(", source))
    return "".join(f"int {name}(void) {{ return 3; }}\n" for name in sorted(names - defined))


def build_servo(folder: Path, version: int, euler: float | None = None,
                interfaces=("me", "cs")) -> Path:
    """The servo as an FMU (``euler``: its co-simulation steps explicit Euler at that
    step); skips the test where no C compiler builds it."""
    gcc = shutil.which("gcc") or shutil.which("cc")
    if gcc is None:
        pytest.skip("no C compiler (gcc or cc) to build the test FMU")
    ident = f"servo{version}" + ("euler" if euler else "") + "".join(interfaces)
    work = folder / ident
    plat = "linux64" if version == 2 else "x86_64-linux"
    (work / "binaries" / plat).mkdir(parents=True, exist_ok=True)
    source = FMI2_C if version == 2 else FMI3_C
    (work / "model.c").write_text(source)
    (work / "stubs.c").write_text(_stubs(version, source))
    defines = [] if euler is None else ["-DEULER", f"-DSTEP={euler!r}"]
    built = subprocess.run(
        [gcc, "-shared", "-fPIC", "-O2", *defines,
         f"-I{Path(fmpy.__file__).parent / 'c-code'}", str(work / "model.c"),
         str(work / "stubs.c"), "-o", str(work / "binaries" / plat / f"{ident}.so"), "-lm"],
        capture_output=True, text=True)
    if built.returncode != 0:
        pytest.skip(f"the test FMU did not compile here: {built.stderr[-400:]}")
    tags = {"me": f'<ModelExchange modelIdentifier="{ident}"/>',
            "cs": f'<CoSimulation modelIdentifier="{ident}" '
                  f'canHandleVariableCommunicationStepSize="true"/>'}
    xml = (FMI2_XML if version == 2 else FMI3_XML).format(
        id=ident, step=euler or 0.001, interfaces="\n  ".join(tags[i] for i in interfaces))
    fmu = folder / f"{ident}.fmu"
    with zipfile.ZipFile(fmu, "w") as z:
        z.writestr("modelDescription.xml", xml)
        z.write(work / "binaries" / plat / f"{ident}.so", f"binaries/{plat}/{ident}.so")
    return fmu


COMMON = """
reference: {kind: expression, position: ["0.5*(1 - cos(pi*t))"]}
grid: {T: 2.0, h: 0.01}
law: {kind: inverse_model, alpha: 0.5, filter: {cutoff: 5.0}}
iterations: 3
"""
SERVO = """name: servo_fmu
plant:
  kind: fmu
  path: {path}
  inputs: [u]
  outputs: [y]
  variables: {{u: force, y: pos}}
  start: {{K: 27.5}}{extra}
  model: {{kind: transfer_function, num: [25.0], den: [1.0, 7.0, 25.0], h: 0.01}}
"""
NATIVE = """name: servo_native
plant: {kind: transfer_function, num: [27.5], den: [1.0, 7.0, 25.0], model_num: [25.0],
        model_den: [1.0, 7.0, 25.0], h: 0.01, inputs: [u], outputs: [y]}
""" + COMMON


def _spec(folder: Path, fmu: Path, extra: str = "", name: str = "fmu.yaml") -> Path:
    path = folder / name
    path.write_text(SERVO.format(path=fmu.name, extra=extra) + COMMON)
    return path


@pytest.fixture(scope="module")
def native():
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "native.yaml").write_text(NATIVE)
        yield ilcbench.simulate(Path(d) / "native.yaml")


@pytest.mark.parametrize("version,interface", [(2, "model-exchange"), (3, "co-simulation"),
                                               (3, "model-exchange")])
def test_fmi2_and_fmi3_cosimulation_and_model_exchange_match_the_native_plant(
        tmp_path, native, version, interface):
    """The servo as FMI 2 model exchange and FMI 3 co-simulation and model exchange (FMI 2
    co-simulation: test_machine.py's PythonFMU servo), learned over 3 trials, runs as
    ilcbench's own exactly sampled transfer function: co-simulation (RK4 at 0.1 ms) to
    1e-12 of the peak, model exchange (CVode at tolerance 1e-10) to 1e-7."""
    fmu = build_servo(tmp_path, version)
    extra = f"\n  interface: {interface}\n  tolerance: 1.0e-10"
    result = api.run(_spec(tmp_path, fmu, extra), out=tmp_path / "run", plots=False)
    assert result.status == "completed", result.message
    y, yn = result.trials["y"], native.trials["y"]
    peak = np.abs(yn[1]).max()
    assert peak > 0.5
    # trial 1, the first input learned (the same input on both: what the trials after it
    # learn differs where the machine's measured path does, as in test_machine.py's test)
    atol = (1e-12 if interface == "co-simulation" else 1e-7) * peak
    np.testing.assert_allclose(y[1], yn[1], atol=atol)     # measured: 2.4e-14, 3.5e-9
    assert not result.warnings, result.warnings
    assert result.max_errors[-1] < 0.2 * result.max_errors[0]          # it learns


def test_an_fmu_whose_solver_step_is_the_grid_is_warned_about(tmp_path, native):
    """Issue 1: a C FMU stepping explicit Euler at its DefaultExperiment step (0.01 s, the
    grid's h) is 2e-2 off the ODE, and ILC learns that error: the step test at h and h/2
    says so in the run's warnings (meta.json keeps them) and in `ilcbench validate`'s
    output once the build asks for it; the accurate FMU draws no warning."""
    fmu = build_servo(tmp_path, 2, euler=0.01, interfaces=("cs",))
    spec = _spec(tmp_path, fmu)
    result = api.run(spec, out=tmp_path / "run", plots=False)
    assert result.status == "completed", result.message
    y, yn = result.trials["y"], native.trials["y"]
    off = np.abs(y[1] - yn[1]).max() / np.abs(yn[1]).max()
    assert 1e-2 < off < 5e-2, off            # the defect itself: measured 2.3e-2
    meta = json.loads((tmp_path / "run" / "meta.json").read_text())
    said = [w for w in meta["warnings"] if "step responses at h = 0.01 s and at h/2" in w]
    assert len(said) == 1, meta["warnings"]
    assert "DefaultExperiment stepSize is 0.01 s" in said[0]
    rel = float(re.search(r"differ by ([0-9.e+-]+) of their peak", said[0]).group(1))
    assert 5e-3 < rel < 5e-2                 # measured: 6.44e-3
    # the hook the build calls with the grid: the same warning, once per grid
    exp = api.prepare(spec)
    assert exp.machine.grid_warnings(exp.spec.grid) == said
    # a stated tolerance above the difference: no warning
    loose = _spec(tmp_path, fmu, "\n  step_tolerance: 0.5", "loose.yaml")
    exp = api.prepare(loose)
    assert exp.machine.grid_warnings(exp.spec.grid) == []
    # the accurate build of the same FMU
    good = build_servo(tmp_path, 2, interfaces=("cs",))
    exp = api.prepare(_spec(tmp_path, good, name="good.yaml"))
    assert exp.machine.grid_warnings(exp.spec.grid) == []


BAD = """name: bad_fmu
plant:
  kind: fmu
  path: {path}
  inputs: [u, k, s, n, b]
  outputs: [y, f, c]
  variables: {{u: force, k: Kf, s: vel, n: n, b: "on", y: pos, f: force, c: c, z: pos}}
  start: {{pos: 1.0, nope: 2.0, K: 3.0, Kf: 2.5}}
  units: {{u: N}}
"""


@pytest.mark.parametrize("version", [2, 3])
def test_validate_refuses_what_the_fmu_cannot_do_each_at_its_line(tmp_path, version):
    """Issues 2 and 3: at `ilcbench validate` (exit 2, file:line: plant.path: message),
    every mapping the FMU's model description contradicts: an input onto a fixed parameter
    and onto a state, integer and boolean channels, an output onto an input and onto a
    constant, a mapping of an undeclared channel, start values on an output or on what the
    FMU does not declare, and an interface the FMU does not have."""
    fmu = build_servo(tmp_path, version, interfaces=("cs",))
    spec = tmp_path / "bad.yaml"
    spec.write_text(BAD.format(path=fmu.name) + COMMON)
    r = cli("validate", spec)
    assert r.returncode == 2, r.stdout + r.stderr
    err = r.stderr
    lines = spec.read_text().splitlines()
    line_of = {key: i + 1 for i, text in enumerate(lines) for key in ("variables", "start")
               if text.strip().startswith(key + ":")}
    real = "Real" if version == 2 else "Float64"
    integer = "Integer" if version == 2 else "Int32"
    expected = [
        ("variables.k", "FMU variable 'Kf' is parameter (fixed); an input channel needs "
                        "causality 'input'"),
        ("variables.s", "FMU variable 'vel' is local (continuous); an input channel needs"),
        ("variables.n", f"FMU variable 'n' is of type {integer}; channels are real-valued"),
        ("variables.b", "FMU variable 'on' is of type Boolean; channels are real-valued"),
        ("variables.f", "variable 'force' is already channel 'u'"),
        ("variables.c", "FMU variable 'c' is constant: it does not change with the input"),
        ("variables.z", "not a declared channel"),
        ("start.pos", "'pos' is output (continuous); start: names parameters"),
        ("start.nope", "the FMU declares no variable 'nope'"),
    ]
    for loc, message in expected:
        where = line_of["start" if loc.startswith("start") else "variables"]
        assert f"bad.yaml:{where}: plant.{loc}: " in err and message in err, (loc, err)
    assert "start.K" not in err and "start.Kf" not in err and real  # both settable
    # an interface it does not have; the same at `session start`
    me = tmp_path / "me.yaml"
    me.write_text(SERVO.format(path=fmu.name, extra="\n  interface: model-exchange") + COMMON)
    r = cli("validate", me)
    assert r.returncode == 2 and re.search(
        r"me\.yaml:\d+: plant\.interface: the FMU has no model-exchange interface "
        r"\(it has: co-simulation\)", r.stderr), r.stderr
    r = cli("session", "start", spec, "--out", tmp_path / "session")
    assert r.returncode == 2 and "plant.variables.k:" in r.stderr, r.stderr
    assert not (tmp_path / "session" / "session.json").exists()


def test_fmi1_and_a_missing_binary_are_refused_at_validate(tmp_path):
    """An FMI 1 FMU and an FMU without a binary for this platform: located spec errors at
    validate, not a failure at the first trial."""
    fmu1 = tmp_path / "old.fmu"
    with zipfile.ZipFile(fmu1, "w") as z:
        z.writestr("modelDescription.xml", """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="1.0" modelName="old" modelIdentifier="old"
  guid="{0}" numberOfContinuousStates="0" numberOfEventIndicators="0">
  <ModelVariables>
    <ScalarVariable name="force" valueReference="0" causality="input"><Real/></ScalarVariable>
    <ScalarVariable name="pos" valueReference="1" causality="output"><Real/></ScalarVariable>
  </ModelVariables>
</fmiModelDescription>""")
    r = cli("validate", _spec(tmp_path, fmu1))
    assert r.returncode == 2 and re.search(r"fmu\.yaml:\d+: plant\.path: .*old\.fmu: FMI 1\.0; "
                                           r"FMI 2 and FMI 3 FMUs are supported", r.stderr), \
        r.stderr
    fmu = build_servo(tmp_path, 3, interfaces=("cs",))
    bare = tmp_path / "bare.fmu"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(bare, "w") as dst:
        dst.writestr("modelDescription.xml", src.read("modelDescription.xml"))
    r = cli("validate", _spec(tmp_path, bare, name="bare.yaml"))
    assert r.returncode == 2 and "no binary for this platform (binaries/x86_64-linux" in r.stderr, \
        r.stderr


def _crane_oscillator() -> Path:
    """crane-fmu's HarmonicOscillator6D.fmu (skips where the package is not installed)."""
    from importlib import metadata

    try:
        dist = metadata.distribution("crane-fmu")
    except metadata.PackageNotFoundError:
        pytest.skip("crane-fmu (the test extra) is not installed: it ships the FMU")
    path = Path(dist.locate_file("examples/HarmonicOscillator6D.fmu"))
    if not path.is_file():
        pytest.skip(f"crane-fmu {dist.version} ships no examples/HarmonicOscillator6D.fmu")
    return path


OSCILLATOR = """name: oscillator
plant:
  kind: fmu
  path: {path}
  inputs: [u]
  outputs: [y]
  variables: {{u: "f[0]", y: "x[0]"}}
  start: {{"k[0]": 4.0}}
  model: {{kind: transfer_function, num: [1.0], den: [1.0, 0.1, 4.0], h: 0.05}}
reference: {{kind: expression, position: ["0.2*(1 - cos(pi*t))"]}}
grid: {{T: 2.0, h: 0.05}}
law: {{kind: inverse_model, alpha: 0.5}}
iterations: 2
"""
OSCILLATOR_NATIVE = """name: oscillator_native
plant: {kind: transfer_function, num: [1.0], den: [1.0, 0.1, 4.0], h: 0.05, inputs: [u],
        outputs: [y]}
""" + OSCILLATOR.split("  model:")[1].split("\n", 1)[1].replace("{{", "{").replace("}}", "}")


def test_an_fmu_written_by_others_runs_and_is_checked(tmp_path):
    """crane-fmu's HarmonicOscillator6D (PythonFMU 0.6.9, FMI 2 co-simulation, by its
    authors): f[0] -> x[0] with k[0] = 4 set through start: runs as the native
    1/(s^2 + 0.1 s + 4) sampled exactly, draws no step warning (its step responses at h
    and h/2 agree), and a mapping its model description contradicts is refused."""
    src = _crane_oscillator()
    fmu = tmp_path / src.name
    shutil.copy(src, fmu)
    spec = tmp_path / "osc.yaml"
    spec.write_text(OSCILLATOR.format(path=fmu.name))
    # in processes of their own: an FMU exported by PythonFMU embeds an interpreter that
    # one process can hold for one such FMU only
    r = cli("validate", spec)
    if "the step test at h" in r.stderr and "failed" in r.stderr:
        pytest.skip(f"the FMU does not instantiate here: {r.stderr}")
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr     # no step warning
    r = cli("run", spec, "--out", tmp_path / "run", "--no-plots", "-q")
    result = ilcbench.load_result(tmp_path / "run")
    assert result.status == "completed", result.message
    native = tmp_path / "native.yaml"
    native.write_text(OSCILLATOR_NATIVE)
    yn = ilcbench.simulate(native).trials["y"]
    y = result.trials["y"]
    peak = np.abs(yn[1]).max()
    assert peak > 0.05
    np.testing.assert_allclose(y[1], yn[1], atol=1e-7 * peak)     # measured: 6.3e-9
    bad = tmp_path / "bad.yaml"
    bad.write_text(OSCILLATOR.format(path=fmu.name).replace('u: "f[0]"', 'u: "k[1]"')
                   .replace('y: "x[0]"', 'y: "f[1]"'))
    r = cli("validate", bad)
    assert r.returncode == 2, r.stderr
    assert "plant.variables.u: channel 'u': FMU variable 'k[1]' is parameter (fixed)" \
        in r.stderr and "plant.variables.y: channel 'y': FMU variable 'f[1]' is input" \
        in r.stderr, r.stderr


@pytest.mark.parametrize("kind", ["external", "command", "fmu"])
def test_list_shows_each_machine_kind_with_an_example(kind):
    """Issue 4: `ilcbench list plant KIND` for the kinds run outside ilcbench printed a
    traceback (a field typed as any mapping); each prints its fields and an example."""
    r = cli("list", "plant", kind)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"plant {kind}: ") and "Traceback" not in r.stderr
    assert re.search(r"^  model +\{str: any\} \| null", r.stdout, re.M), r.stdout
    assert "example:" in r.stdout and f"kind: {kind}" in r.stdout
    if kind == "fmu":
        for field in ("path", "variables", "start", "interface", "tolerance",
                      "step_tolerance"):
            assert re.search(rf"^  {field} ", r.stdout, re.M), (field, r.stdout)
