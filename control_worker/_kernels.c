/*
 * control_worker._kernels: the per-tick arithmetic, compiled.
 *
 * Each kernel is a step-for-step twin of a plain-Python reference that stays
 * in the package (the tests hold the two to each other, and the package runs
 * on the references where this module is not built):
 *
 *   KinematicsCore     control_worker/kinematics_core.py  ScalarCore
 *   HydraulicsCore     control_worker/simulation/hydraulics.py  HydraulicsReference
 *   quantise           control_worker/simulation/sensors.py  quantise_reference
 *
 * Conventions (report, ch. 4 and App. A): a pose is [x, y, z, θx, θy, θz] in the
 * box frame with Ψ = Rz(θz)·Ry(θy)·Rx(θx) (Eq. 4.7); l_j = |Ψ r0j + (v0 − q0j) + d|
 * (Eq. 4.9); row j of J_k = ∂l/∂u is [n_j, (r_j × n_j)ᵀ·E(θ)] (Eq. A.4).
 * No fast-math: the arithmetic is IEEE, in the reference's order where it matters.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>

#define LENGTH_TOLERANCE_M 1e-12
#define MAX_ITERATIONS 50
#define JACOBIAN_REFRESH 1e-4
#define FOLLOW_STEP 1e-5
#define FOLLOW_REFRESH 1e-5
#define MAX_STEP 0.2

/* ---- six floats in and out ---------------------------------------------------- */

/* Six doubles from a list, a tuple, a float64 buffer (numpy) or any sequence. */
static int read6(PyObject *obj, double out[6], const char *what)
{
    if (PyList_CheckExact(obj) || PyTuple_CheckExact(obj)) {
        int list = PyList_CheckExact(obj);
        if ((list ? PyList_GET_SIZE(obj) : PyTuple_GET_SIZE(obj)) != 6) {
            PyErr_Format(PyExc_ValueError, "%s must have 6 values", what);
            return -1;
        }
        for (int i = 0; i < 6; i++) {
            PyObject *item = list ? PyList_GET_ITEM(obj, i) : PyTuple_GET_ITEM(obj, i);
            out[i] = PyFloat_CheckExact(item) ? PyFloat_AS_DOUBLE(item) : PyFloat_AsDouble(item);
            if (out[i] == -1.0 && PyErr_Occurred())
                return -1;
        }
        return 0;
    }
    if (PyObject_CheckBuffer(obj)) {
        Py_buffer view;
        if (PyObject_GetBuffer(obj, &view, PyBUF_FORMAT | PyBUF_C_CONTIGUOUS) == 0) {
            int ok = view.len == 6 * (Py_ssize_t)sizeof(double) && view.format
                     && (strcmp(view.format, "d") == 0 || strcmp(view.format, "<d") == 0
                         || strcmp(view.format, "=d") == 0);
            if (ok)
                memcpy(out, view.buf, 6 * sizeof(double));
            PyBuffer_Release(&view);
            if (ok)
                return 0;
        } else {
            PyErr_Clear();
        }
    }
    PyObject *seq = PySequence_Fast(obj, what);
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 6) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "%s must have 6 values", what);
        return -1;
    }
    for (int i = 0; i < 6; i++) {
        out[i] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (out[i] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

static PyObject *list6(const double v[6])
{
    PyObject *out = PyList_New(6);
    if (out == NULL)
        return NULL;
    for (int i = 0; i < 6; i++) {
        PyObject *f = PyFloat_FromDouble(v[i]);
        if (f == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, i, f);
    }
    return out;
}

/* Largest |v_i|, or NaN if any v_i is not a number. */
static double worst6(const double v[6])
{
    double worst = 0.0;
    for (int i = 0; i < 6; i++) {
        double a = fabs(v[i]);
        if (isnan(a))
            return NAN;
        if (a > worst)
            worst = a;
    }
    return worst;
}

static void matvec6(const double m[6][6], const double v[6], double out[6])
{
    for (int i = 0; i < 6; i++)
        out[i] = m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2]
               + m[i][3] * v[3] + m[i][4] * v[4] + m[i][5] * v[5];
}

static void matvec3(const double m[3][3], const double v[3], double out[3])
{
    for (int i = 0; i < 3; i++)
        out[i] = m[i][0] * v[0] + m[i][1] * v[1] + m[i][2] * v[2];
}

/* Gauss-Jordan inverse with partial pivoting; -1 if singular or not finite. */
static int invert6(const double a[6][6], double inv[6][6])
{
    double m[6][12];
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) {
            m[i][j] = a[i][j];
            m[i][j + 6] = i == j ? 1.0 : 0.0;
        }
    for (int col = 0; col < 6; col++) {
        int pivot = col;
        for (int r = col + 1; r < 6; r++)
            if (fabs(m[r][col]) > fabs(m[pivot][col]))
                pivot = r;
        if (m[pivot][col] == 0.0 || !isfinite(m[pivot][col]))
            return -1;
        if (pivot != col)
            for (int j = 0; j < 12; j++) {
                double t = m[col][j];
                m[col][j] = m[pivot][j];
                m[pivot][j] = t;
            }
        double scale = 1.0 / m[col][col];
        for (int j = 0; j < 12; j++)
            m[col][j] *= scale;
        for (int r = 0; r < 6; r++) {
            if (r == col || m[r][col] == 0.0)
                continue;
            double f = m[r][col];
            for (int j = 0; j < 12; j++)
                m[r][j] -= f * m[col][j];
        }
    }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) {
            inv[i][j] = m[i][j + 6];
            if (!isfinite(inv[i][j]))
                return -1;
        }
    return 0;
}

/* ---- KinematicsCore ------------------------------------------------------------ */

typedef struct {
    PyObject_HEAD
    double pins[6][6];      /* r0j (3) and v0 − q0j (3) */
    double l0[6];
    double psi[9];          /* Ψ of the last lengths() */
    double pose[6];         /* the last solved pose */
    double target[6];       /* the lengths it solved */
    int has_target;
    int has_jinv;
    double jinv[6][6], jinv_t[6][6];
    double e_t[3][3];
    double drift;           /* bound on the pose change since J_k was evaluated */
    int last_iterations;
    double last_residual;
    const char *failure;
} Core;

/* Eq. (4.9); leaves Ψ in core->psi. */
static void core_lengths(Core *c, const double u[6], double out[6])
{
    double cx = cos(u[3]), sx = sin(u[3]), cy = cos(u[4]), sy = sin(u[4]);
    double cz = cos(u[5]), sz = sin(u[5]);
    double *r = c->psi;
    r[0] = cz * cy; r[1] = cz * sy * sx - sz * cx; r[2] = cz * sy * cx + sz * sx;
    r[3] = sz * cy; r[4] = sz * sy * sx + cz * cx; r[5] = sz * sy * cx - cz * sx;
    r[6] = -sy;     r[7] = cy * sx;                r[8] = cy * cx;
    for (int j = 0; j < 6; j++) {
        const double *p = c->pins[j];
        double v0 = r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + p[3] + u[0];
        double v1 = r[3] * p[0] + r[4] * p[1] + r[5] * p[2] + p[4] + u[1];
        double v2 = r[6] * p[0] + r[7] * p[1] + r[8] * p[2] + p[5] + u[2];
        out[j] = sqrt(v0 * v0 + v1 * v1 + v2 * v2);
    }
}

/* Rows of J_k (Eq. A.4) at u, with Ψ and the lengths at u already evaluated. */
static void core_rows(Core *c, const double u[6], const double lengths[6], double rows[6][6])
{
    const double *r = c->psi;
    double cy = cos(u[4]), sy = sin(u[4]), cz = cos(u[5]), sz = sin(u[5]);
    double e00 = cz * cy, e10 = sz * cy, e20 = -sy, e01 = -sz, e11 = cz;   /* E(θ) */
    for (int j = 0; j < 6; j++) {
        const double *p = c->pins[j];
        double m0 = r[0] * p[0] + r[1] * p[1] + r[2] * p[2];
        double m1 = r[3] * p[0] + r[4] * p[1] + r[5] * p[2];
        double m2 = r[6] * p[0] + r[7] * p[1] + r[8] * p[2];
        double inv = 1.0 / lengths[j];
        double n0 = (m0 + p[3] + u[0]) * inv, n1 = (m1 + p[4] + u[1]) * inv;
        double n2 = (m2 + p[5] + u[2]) * inv;
        double c0 = m1 * n2 - m2 * n1, c1 = m2 * n0 - m0 * n2, c2 = m0 * n1 - m1 * n0;
        rows[j][0] = n0; rows[j][1] = n1; rows[j][2] = n2;
        rows[j][3] = c0 * e00 + c1 * e10 + c2 * e20;
        rows[j][4] = c0 * e01 + c1 * e11;
        rows[j][5] = c2;
    }
}

/* Cache J_k⁻¹, J_k⁻ᵀ and Eᵀ at u; -1 (failure set) if J_k is singular. */
static int core_refresh(Core *c, const double u[6], const double lengths[6])
{
    double rows[6][6], inv[6][6];
    core_rows(c, u, lengths, rows);
    if (invert6(rows, inv) < 0) {
        c->failure = "singular";
        return -1;
    }
    for (int i = 0; i < 6; i++)
        for (int j = 0; j < 6; j++) {
            c->jinv[i][j] = inv[i][j];
            c->jinv_t[i][j] = inv[j][i];
        }
    double cy = cos(u[4]), sy = sin(u[4]), cz = cos(u[5]), sz = sin(u[5]);
    double et[3][3] = {{cz * cy, sz * cy, -sy}, {-sz, cz, 0.0}, {0.0, 0.0, 1.0}};
    memcpy(c->e_t, et, sizeof et);
    c->drift = 0.0;
    c->has_jinv = 1;
    return 0;
}

static int core_stale(Core *c)
{
    return !c->has_jinv || c->drift > JACOBIAN_REFRESH;
}

/* Modified Newton-Raphson (App. A, Fig. A.1); see ScalarCore.forward. 0 or -1. */
static int core_forward(Core *c, const double strokes[6], const double *guess, double out[6])
{
    double target[6], pose[6], lengths[6], res[6], step[6];
    double worst = 0.0, previous = INFINITY;
    c->failure = "";
    for (int i = 0; i < 6; i++)
        target[i] = strokes[i] + c->l0[i];
    if (guess != NULL) {
        memcpy(pose, guess, sizeof pose);
        c->has_jinv = c->has_target = 0;
    } else {
        memcpy(pose, c->pose, sizeof pose);
    }
    if (core_stale(c)) {
        core_lengths(c, pose, lengths);
        if (core_refresh(c, pose, lengths) < 0)
            return -1;
    }
    for (int iteration = 0; iteration <= MAX_ITERATIONS; iteration++) {
        if (iteration == 0 && c->has_target) {
            /* The last pose solved the last target to 1e-12 m: its residual is known. */
            for (int i = 0; i < 6; i++)
                res[i] = target[i] - c->target[i];
            worst = worst6(res);
            if (worst == 0.0) {
                c->last_iterations = 0;
                memcpy(out, pose, sizeof pose);
                return 0;
            }
        } else {
            core_lengths(c, pose, lengths);
            for (int i = 0; i < 6; i++)
                res[i] = target[i] - lengths[i];
            worst = worst6(res);
            if (worst <= LENGTH_TOLERANCE_M) {
                c->last_iterations = iteration;
                c->last_residual = worst;
                memcpy(c->pose, pose, sizeof pose);
                memcpy(c->target, target, sizeof target);
                c->has_target = 1;
                memcpy(out, pose, sizeof pose);
                return 0;
            }
            if (worst > 0.1 * previous && core_refresh(c, pose, lengths) < 0)
                return -1;
        }
        if (iteration == MAX_ITERATIONS || !isfinite(worst))
            break;
        previous = worst;
        matvec6((const double (*)[6])c->jinv, res, step);
        double largest = worst6(step);
        if (largest > MAX_STEP) {            /* far from the solution: a damped step */
            double scale = MAX_STEP / largest;
            for (int i = 0; i < 6; i++)
                step[i] *= scale;
            largest = MAX_STEP;
        }
        c->drift += largest;
        for (int i = 0; i < 6; i++)
            pose[i] += step[i];
    }
    memset(c->pose, 0, sizeof c->pose);
    c->has_target = c->has_jinv = 0;
    c->failure = "diverged";
    c->last_residual = worst;
    return -1;
}

static int Core_init(Core *self, PyObject *args, PyObject *kwds)
{
    static char *names[] = {"pins", "l0", NULL};
    PyObject *pins, *l0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OO", names, &pins, &l0))
        return -1;
    PyObject *seq = PySequence_Fast(pins, "pins must be a sequence");
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 6) {
        Py_DECREF(seq);
        PyErr_SetString(PyExc_ValueError, "a core needs 6 pins of 6 floats and 6 initial lengths");
        return -1;
    }
    for (int j = 0; j < 6; j++)
        if (read6(PySequence_Fast_GET_ITEM(seq, j), self->pins[j], "a pin") < 0) {
            Py_DECREF(seq);
            return -1;
        }
    Py_DECREF(seq);
    if (read6(l0, self->l0, "l0") < 0)
        return -1;
    memset(self->pose, 0, sizeof self->pose);
    self->has_target = self->has_jinv = 0;
    self->drift = 0.0;
    self->last_iterations = 0;
    self->last_residual = 0.0;
    self->failure = "";
    return 0;
}

static PyObject *Core_lengths(Core *self, PyObject *pose)
{
    double u[6], l[6];
    if (read6(pose, u, "pose") < 0)
        return NULL;
    core_lengths(self, u, l);
    return list6(l);
}

static PyObject *Core_jacobian_rows(Core *self, PyObject *pose)
{
    double u[6], l[6], rows[6][6];
    if (read6(pose, u, "pose") < 0)
        return NULL;
    core_lengths(self, u, l);
    core_rows(self, u, l, rows);
    PyObject *out = PyList_New(6);
    if (out == NULL)
        return NULL;
    for (int j = 0; j < 6; j++) {
        PyObject *row = Py_BuildValue("(dddddd)", rows[j][0], rows[j][1], rows[j][2],
                                      rows[j][3], rows[j][4], rows[j][5]);
        if (row == NULL) {
            Py_DECREF(out);
            return NULL;
        }
        PyList_SET_ITEM(out, j, row);
    }
    return out;
}

static PyObject *Core_forward(Core *self, PyObject *const *args, Py_ssize_t nargs)
{
    double strokes[6], guess[6], out[6];
    if (nargs < 1 || nargs > 2) {
        PyErr_SetString(PyExc_TypeError, "forward(strokes, guess=None)");
        return NULL;
    }
    if (read6(args[0], strokes, "strokes") < 0)
        return NULL;
    int guessed = nargs == 2 && args[1] != Py_None;
    if (guessed && read6(args[1], guess, "guess") < 0)
        return NULL;
    if (core_forward(self, strokes, guessed ? guess : NULL, out) < 0)
        Py_RETURN_NONE;
    return list6(out);
}

static PyObject *Core_tick_loads(Core *self, PyObject *forces)
{
    double f[6], g[6], l[6], rows[6][6], loads[6];
    if (read6(forces, f, "forces") < 0)
        return NULL;
    const double *u = self->pose;
    double cy = cos(u[4]);
    if (cy == 0.0) {                                 /* θy = ±90°: E is singular */
        self->failure = "singular";
        Py_RETURN_NONE;
    }
    core_lengths(self, u, l);                        /* J_k at the last pose, exact */
    core_rows(self, u, l, rows);
    for (int k = 0; k < 6; k++) {                    /* J_kᵀ f, in the reference's order */
        double sum = 0.0;
        for (int j = 0; j < 6; j++)
            sum += rows[j][k] * f[j];
        g[k] = sum;
    }
    double sy = sin(u[4]), cz = cos(u[5]), sz = sin(u[5]);
    /* E⁻ᵀ, with E⁻¹ = [[cz/cy, sz/cy, 0], [−sz, cz, 0], [cz·sy/cy, sz·sy/cy, 1]] (ZYX rates) */
    double e_inv_t[3][3] = {{cz / cy, -sz, cz * sy / cy}, {sz / cy, cz, sz * sy / cy}, {0.0, 0.0, 1.0}};
    loads[0] = g[0]; loads[1] = g[1]; loads[2] = g[2];
    matvec3((const double (*)[3])e_inv_t, g + 3, loads + 3);       /* M = E⁻ᵀ (J_kᵀ f)[3:] */
    return list6(loads);
}

static PyObject *Core_follow(Core *self, PyObject *strokes_obj)
{
    double strokes[6], lengths[6], res[6], step[6], out[6];
    if (read6(strokes_obj, strokes, "strokes") < 0)
        return NULL;
    core_lengths(self, self->pose, lengths);
    if ((!self->has_jinv || self->drift > FOLLOW_REFRESH)
            && core_refresh(self, self->pose, lengths) < 0)
        Py_RETURN_NONE;
    for (int i = 0; i < 6; i++)
        res[i] = strokes[i] + self->l0[i] - lengths[i];
    matvec6((const double (*)[6])self->jinv, res, step);
    double largest = worst6(step);
    if (!(largest <= FOLLOW_STEP)) {
        if (core_forward(self, strokes, NULL, out) < 0)
            Py_RETURN_NONE;
        return list6(out);
    }
    self->drift += largest;
    for (int i = 0; i < 6; i++)
        self->pose[i] += step[i];
    self->has_target = 0;
    return list6(self->pose);
}

static PyObject *Core_follow_forces(Core *self, PyObject *loads_obj)
{
    double loads[6], generalized[6], out[6];
    if (read6(loads_obj, loads, "loads") < 0)
        return NULL;
    generalized[0] = loads[0]; generalized[1] = loads[1]; generalized[2] = loads[2];
    matvec3((const double (*)[3])self->e_t, loads + 3, generalized + 3);   /* [F; Eᵀ M] */
    matvec6((const double (*)[6])self->jinv_t, generalized, out);        /* J_k⁻ᵀ · */
    return list6(out);
}

static PyObject *Core_get_last_pose(Core *self, void *closure)
{
    return list6(self->pose);
}

static PyMethodDef Core_methods[] = {
    {"lengths", (PyCFunction)Core_lengths, METH_O, "Eq. (4.9): lengths at a box-frame pose."},
    {"jacobian_rows", (PyCFunction)Core_jacobian_rows, METH_O, "Rows of J_k (Eq. A.4) at a pose."},
    {"forward", (PyCFunction)(void (*)(void))Core_forward, METH_FASTCALL,
     "forward(strokes, guess=None): the pose, or None (see failure)."},
    {"tick_loads", (PyCFunction)Core_tick_loads, METH_O, "Loads at the last pose (J_k evaluated there)."},
    {"follow", (PyCFunction)Core_follow, METH_O, "One Newton step towards strokes that moved a little."},
    {"follow_forces", (PyCFunction)Core_follow_forces, METH_O, "f = J_k⁻ᵀ·[F; Eᵀ M] at the last pose."},
    {NULL}
};

static PyObject *Core_get_failure(Core *self, void *closure)
{
    return PyUnicode_FromString(self->failure ? self->failure : "");   /* NULL before __init__ */
}

static PyObject *Core_get_iterations(Core *self, void *closure)
{
    return PyLong_FromLong(self->last_iterations);
}

static PyObject *Core_get_residual(Core *self, void *closure)
{
    return PyFloat_FromDouble(self->last_residual);
}

static PyGetSetDef Core_getset[] = {
    {"last_pose", (getter)Core_get_last_pose, NULL, "The last solved pose (box frame).", NULL},
    {"last_iterations", (getter)Core_get_iterations, NULL, "Newton iterations of the last forward.", NULL},
    {"last_residual", (getter)Core_get_residual, NULL, "Largest length residual at the end, m.", NULL},
    {"failure", (getter)Core_get_failure, NULL, "Why the last call returned None ('' if it did not).", NULL},
    {NULL}
};

static PyTypeObject CoreType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "control_worker._kernels.KinematicsCore",
    .tp_doc = "Compiled twin of control_worker.kinematics_core.ScalarCore.",
    .tp_basicsize = sizeof(Core),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Core_init,
    .tp_methods = Core_methods,
    .tp_getset = Core_getset,
};

/* ---- the simulated actuators' hydraulics -------------------------------------------- */

/* HydraulicsCore: DAC, analog P loop, valve, oil column, pistons and the moving
 * mass of the six actuators; the twin of simulation/hydraulics.py
 * HydraulicsReference, operation for operation (see its docstring for the
 * equations). */
typedef struct {
    PyObject_HEAD
    double area[6], half[6], dead[6], kq[6], leak[6], null[6], scale[6], dac[6];
    double kp, ps, bulk, damping, mp, low, tau;
    double x[6], vel[6], p[6], spool[6], valve[6], cmd[6], oil[6], acc[6];
    double minv[6][6], kact[6][6];
} Hydraulics;

static int read36(PyObject *obj, double out[6][6], const char *what)
{
    PyObject *seq = PySequence_Fast(obj, what);
    if (seq == NULL)
        return -1;
    if (PySequence_Fast_GET_SIZE(seq) != 36) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "%s needs 36 values", what);
        return -1;
    }
    for (int i = 0; i < 36; i++) {
        out[i / 6][i % 6] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, i));
        if (out[i / 6][i % 6] == -1.0 && PyErr_Occurred()) {
            Py_DECREF(seq);
            return -1;
        }
    }
    Py_DECREF(seq);
    return 0;
}

static int Hydraulics_init(Hydraulics *self, PyObject *args, PyObject *kwds)
{
    PyObject *six[8];
    if (kwds != NULL && PyDict_GET_SIZE(kwds) > 0) {
        PyErr_SetString(PyExc_TypeError, "HydraulicsCore takes positional arguments only");
        return -1;
    }
    if (!PyArg_ParseTuple(args, "OOOOOOOOddddddd", &six[0], &six[1], &six[2], &six[3], &six[4],
                          &six[5], &six[6], &six[7], &self->kp, &self->ps, &self->bulk,
                          &self->damping, &self->mp, &self->low, &self->tau))
        return -1;
    double *into[8] = {self->area, self->half, self->dead, self->kq, self->leak, self->null,
                       self->scale, self->dac};
    for (int i = 0; i < 8; i++)
        if (read6(six[i], into[i], "every per-actuator parameter") < 0)
            return -1;
    memset(self->x, 0, sizeof self->x);
    memset(self->vel, 0, sizeof self->vel);
    memset(self->p, 0, sizeof self->p);
    memset(self->spool, 0, sizeof self->spool);
    memset(self->valve, 0, sizeof self->valve);
    memset(self->cmd, 0, sizeof self->cmd);
    memset(self->oil, 0, sizeof self->oil);
    memset(self->acc, 0, sizeof self->acc);
    memset(self->minv, 0, sizeof self->minv);
    memset(self->kact, 0, sizeof self->kact);
    for (int j = 0; j < 6; j++)
        self->minv[j][j] = 1.0 / self->mp;
    return 0;
}

static PyObject *Hydraulics_set_dynamics(Hydraulics *self, PyObject *const *args, Py_ssize_t nargs)
{
    double minv[6][6], kact[6][6];
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "set_dynamics(inverse_mass, stiffness)");
        return NULL;
    }
    if (read36(args[0], minv, "inverse mass and stiffness") < 0
            || read36(args[1], kact, "inverse mass and stiffness") < 0)
        return NULL;
    memcpy(self->minv, minv, sizeof minv);
    memcpy(self->kact, kact, sizeof kact);
    Py_RETURN_NONE;
}

static PyObject *Hydraulics_set_state(Hydraulics *self, PyObject *const *args, Py_ssize_t nargs)
{
    double x[6], p[6];
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "set_state(strokes, pressures)");
        return NULL;
    }
    if (read6(args[0], x, "strokes") < 0 || read6(args[1], p, "pressures") < 0)
        return NULL;
    memcpy(self->x, x, sizeof x);
    memcpy(self->p, p, sizeof p);
    memset(self->vel, 0, sizeof self->vel);
    memset(self->acc, 0, sizeof self->acc);
    Py_RETURN_NONE;
}

static PyObject *Hydraulics_write_commands(Hydraulics *self, PyObject *commands)
{
    double c[6];
    if (read6(commands, c, "commands") < 0)
        return NULL;
    for (int j = 0; j < 6; j++) {
        if (isnan(c[j])) {                 /* that loop's valve closes */
            self->cmd[j] = c[j];
            continue;
        }
        double h = self->half[j];
        double v = c[j] > h ? h : (c[j] < -h ? -h : c[j]);
        self->cmd[j] = floor(v / self->dac[j] + 0.5) * self->dac[j];
    }
    Py_RETURN_NONE;
}

static PyObject *Hydraulics_rod_forces(Hydraulics *self, PyObject *unused)
{
    double f[6];
    for (int j = 0; j < 6; j++)
        f[j] = self->area[j] * self->p[j] - self->damping * self->vel[j] - self->mp * self->acc[j];
    return list6(f);
}

/* advance(forces, pressure, dt, substeps, stalled) */
static PyObject *Hydraulics_advance(Hydraulics *self, PyObject *const *args, Py_ssize_t nargs)
{
    double f0[6], x0[6], flow[6] = {0}, net[6];
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "advance(forces, pressure, dt, substeps, stalled)");
        return NULL;
    }
    if (read6(args[0], f0, "forces") < 0)
        return NULL;
    long pressure = PyLong_AsLong(args[1]);
    double dt = PyFloat_AsDouble(args[2]);
    long substeps = PyLong_AsLong(args[3]);
    long stalled = PyLong_AsLong(args[4]);
    if (PyErr_Occurred())
        return NULL;
    if (substeps < 1) {
        PyErr_SetString(PyExc_ValueError, "substeps must be at least 1");
        return NULL;
    }
    double *x = self->x, *vel = self->vel, *p = self->p, *spool = self->spool, *acc = self->acc;
    memcpy(x0, x, sizeof x0);
    double h = dt / (double)substeps;
    double alpha = h / self->tau;
    if (alpha > 1.0)
        alpha = 1.0;
    double ps = pressure == 2 ? self->ps : self->ps * self->low;
    double flow_scale = pressure == 2 ? 1.0 : sqrt(self->low);
    for (long n = 0; n < substeps; n++) {
        for (int j = 0; j < 6; j++) {
            double i = self->kp * (self->cmd[j] - x[j] * self->scale[j]) + self->null[j];
            i = isnan(i) ? 0.0 : (i > 1.0 ? 1.0 : (i < -1.0 ? -1.0 : i));
            self->valve[j] = i;
            if (pressure == 0) {
                spool[j] = i;
                flow[j] = 0.0;
                continue;
            }
            spool[j] += alpha * (i - spool[j]);
            double drop = spool[j] >= 0.0 ? 1.0 - p[j] / ps : 1.0 + p[j] / ps;
            double root = drop >= 0.0 ? sqrt(drop) : -sqrt(-drop);
            flow[j] = self->kq[j] * flow_scale * spool[j] * root;
        }
        for (int j = 0; j < 6; j++) {
            double ext = f0[j];
            for (int k = 0; k < 6; k++)
                ext += self->kact[j][k] * (x[k] - x0[k]);
            double volume_a = self->dead[j] + self->area[j] * (self->half[j] + x[j]);
            double volume_b = self->dead[j] + self->area[j] * (self->half[j] - x[j]);
            p[j] += h * self->bulk * (1.0 / volume_a + 1.0 / volume_b)
                    * (flow[j] - self->area[j] * vel[j] - self->leak[j] * p[j]);
            net[j] = self->area[j] * p[j] - ext - self->damping * vel[j];
        }
        for (int j = 0; j < 6; j++) {
            double a = 0.0;
            for (int k = 0; k < 6; k++)
                a += self->minv[j][k] * net[k];
            acc[j] = a;
        }
        for (int j = 0; j < 6; j++) {
            self->oil[j] += h * flow[j];
            if (j == stalled) {
                vel[j] = 0.0;
                acc[j] = 0.0;
                continue;
            }
            vel[j] += h * acc[j];
            x[j] += h * vel[j];
            if (x[j] > self->half[j] || x[j] < -self->half[j]) {   /* the end stop */
                x[j] = x[j] > 0.0 ? self->half[j] : -self->half[j];
                vel[j] = 0.0;
                acc[j] = 0.0;
            }
        }
    }
    Py_RETURN_NONE;
}

#define HYDRAULICS_GETTER(field)                                               \
    static PyObject *Hydraulics_get_##field(Hydraulics *self, void *closure)  \
    {                                                                          \
        return list6(self->field);                                             \
    }
HYDRAULICS_GETTER(x)
HYDRAULICS_GETTER(vel)
HYDRAULICS_GETTER(p)
HYDRAULICS_GETTER(spool)
HYDRAULICS_GETTER(valve)
HYDRAULICS_GETTER(cmd)
HYDRAULICS_GETTER(oil)

static PyMethodDef Hydraulics_methods[] = {
    {"set_dynamics", (PyCFunction)(void (*)(void))Hydraulics_set_dynamics, METH_FASTCALL,
     "M⁻¹ and the specimen's K in actuator space, 36 values each, row-major."},
    {"set_state", (PyCFunction)(void (*)(void))Hydraulics_set_state, METH_FASTCALL,
     "Pistons at rest at true strokes holding load pressures."},
    {"write_commands", (PyCFunction)Hydraulics_write_commands, METH_O, "The DAC: clip and quantise."},
    {"rod_forces", (PyCFunction)Hydraulics_rod_forces, METH_NOARGS, "A·p − b·v − m_p·a (N)."},
    {"advance", (PyCFunction)(void (*)(void))Hydraulics_advance, METH_FASTCALL,
     "advance(forces, pressure, dt, substeps, stalled): one tick."},
    {NULL}
};

static PyGetSetDef Hydraulics_getset[] = {
    {"strokes", (getter)Hydraulics_get_x, NULL, "True piston strokes (m).", NULL},
    {"velocities", (getter)Hydraulics_get_vel, NULL, "Piston speeds (m/s).", NULL},
    {"pressures", (getter)Hydraulics_get_p, NULL, "Load pressures p_A − p_B (Pa).", NULL},
    {"spools", (getter)Hydraulics_get_spool, NULL, "Valve spools (−1..1).", NULL},
    {"valves", (getter)Hydraulics_get_valve, NULL, "What each loop asks of its valve.", NULL},
    {"commands", (getter)Hydraulics_get_cmd, NULL, "The DAC's outputs (m).", NULL},
    {"oil_delivered", (getter)Hydraulics_get_oil, NULL, "∫Q dt per valve (m³).", NULL},
    {NULL}
};

static PyTypeObject HydraulicsType = {
    PyVarObject_HEAD_INIT(NULL, 0)
    .tp_name = "control_worker._kernels.HydraulicsCore",
    .tp_doc = "Compiled twin of control_worker.simulation.hydraulics.HydraulicsReference.",
    .tp_basicsize = sizeof(Hydraulics),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Hydraulics_init,
    .tp_methods = Hydraulics_methods,
    .tp_getset = Hydraulics_getset,
};

/* ---- the transducers ---------------------------------------------------------------- */

/* quantise(true_values, noise, full_scale, per_step, step) -> readings
 * value + noise, clipped to ±full_scale, rounded to the ADC step; see
 * sensors.quantise_reference. */
static PyObject *quantise(PyObject *module, PyObject *const *args, Py_ssize_t nargs)
{
    double value[6], noise[6], full[6], per[6], q[6];
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError, "quantise takes 5 arguments");
        return NULL;
    }
    if (read6(args[0], value, "values") < 0 || read6(args[1], noise, "noise") < 0
            || read6(args[2], full, "full scale") < 0 || read6(args[3], per, "per step") < 0
            || read6(args[4], q, "step") < 0)
        return NULL;
    for (int i = 0; i < 6; i++) {
        double v = value[i] + noise[i];
        if (v > full[i])
            v = full[i];
        else if (v < -full[i])
            v = -full[i];
        value[i] = floor(v * per[i] + 0.5) * q[i];
    }
    return list6(value);
}

static PyMethodDef module_methods[] = {
    {"quantise", (PyCFunction)(void (*)(void))quantise, METH_FASTCALL,
     "Noisy, clipped, quantised readings of six channels."},
    {NULL}
};

static struct PyModuleDef kernels_module = {
    PyModuleDef_HEAD_INIT, "control_worker._kernels",
    "Compiled per-tick kernels; plain-Python twins are the references.", -1, module_methods,
};

PyMODINIT_FUNC PyInit__kernels(void)
{
    if (PyType_Ready(&CoreType) < 0 || PyType_Ready(&HydraulicsType) < 0)
        return NULL;
    PyObject *module = PyModule_Create(&kernels_module);
    if (module == NULL)
        return NULL;
    Py_INCREF(&CoreType);
    if (PyModule_AddObject(module, "KinematicsCore", (PyObject *)&CoreType) < 0) {
        Py_DECREF(&CoreType);
        Py_DECREF(module);
        return NULL;
    }
    Py_INCREF(&HydraulicsType);
    if (PyModule_AddObject(module, "HydraulicsCore", (PyObject *)&HydraulicsType) < 0) {
        Py_DECREF(&HydraulicsType);
        Py_DECREF(module);
        return NULL;
    }
    /* The solver's constants, for the test that holds them to kinematics_core's. */
    static const struct { const char *name; double value; } constants[] = {
        {"LENGTH_TOLERANCE_M", LENGTH_TOLERANCE_M}, {"MAX_ITERATIONS", MAX_ITERATIONS},
        {"JACOBIAN_REFRESH", JACOBIAN_REFRESH}, {"FOLLOW_STEP", FOLLOW_STEP},
        {"FOLLOW_REFRESH", FOLLOW_REFRESH}, {"MAX_STEP", MAX_STEP},
    };
    for (size_t i = 0; i < sizeof constants / sizeof constants[0]; i++) {
        PyObject *value = PyFloat_FromDouble(constants[i].value);
        if (value == NULL || PyModule_AddObject(module, constants[i].name, value) < 0) {
            Py_XDECREF(value);
            Py_DECREF(module);
            return NULL;
        }
    }
    return module;
}
