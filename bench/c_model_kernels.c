/* The five whole-array model kernels of fnc_service/model/kernels/model_kernels.py in C, for
 * bench/bench_kernel_build.py only (docs/kernels.md): is a plain C extension a possible
 * replacement of numba.pycc? Same loops, same expression order as the numba versions, built
 * without fast-math and with -ffp-contract=off, so the results are bit-identical (the
 * benchmark checks it). Arrays come in through the buffer protocol (C-contiguous float64,
 * bool as one byte); shapes are taken from buffer lengths as the Python callers guarantee
 * them. Not shipped: see docs/kernels.md for what shipping would take.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdlib.h>
#include <string.h>

#define NF(b) ((b).len / (Py_ssize_t)sizeof(double))

static PyObject *transitions_dense(PyObject *self, PyObject *args) {
    Py_buffer td, x, s;
    double tthr;
    if (!PyArg_ParseTuple(args, "w*y*y*d", &td, &x, &s, &tthr)) return NULL;
    double *T = td.buf;
    const double *X = x.buf, *S = s.buf;
    Py_ssize_t n_rows = NF(x), m = NF(s);
    for (Py_ssize_t row = 0; row < n_rows; row++) {
        double xr = X[row];
        if (xr > tthr && xr != 0.0) {
            double *tr = T + row * m;
            for (Py_ssize_t k = 0; k < m; k++) {
                double sk = S[k];
                if (sk > tthr && sk != 0.0) tr[k] += xr * sk;
            }
        }
    }
    PyBuffer_Release(&td); PyBuffer_Release(&x); PyBuffer_Release(&s);
    Py_RETURN_NONE;
}

static PyObject *rewards_whole(PyObject *self, PyObject *args) {
    Py_buffer x, q, r, present, occ;
    double alpha;
    int boost;
    if (!PyArg_ParseTuple(args, "y*w*y*y*y*dp", &x, &q, &r, &present, &occ, &alpha, &boost))
        return NULL;
    const double *X = x.buf, *R = r.buf, *O = occ.buf;
    const unsigned char *P = present.buf;
    double *Q = q.buf;
    Py_ssize_t n_rows = NF(x), k_n = present.len, k0 = -1, k1 = -1, n_p = 0;
    for (Py_ssize_t k = 0; k < k_n; k++) {
        if (P[k]) {
            if (n_p == 0) k0 = k;
            else if (n_p == 1) k1 = k;
            n_p++;
        }
    }
    if (n_p == 1) {
        double *q0 = Q + k0 * n_rows, r0 = R[k0];
        for (Py_ssize_t row = 0; row < n_rows; row++) {
            double rate = boost ? alpha + 1.0 / (1.0 + O[row]) : alpha;
            double v = q0[row];
            q0[row] = v + (r0 - v) * X[row] * rate;
        }
    } else if (n_p == 2) {
        double *q0 = Q + k0 * n_rows, *q1 = Q + k1 * n_rows, r0 = R[k0], r1 = R[k1];
        for (Py_ssize_t row = 0; row < n_rows; row++) {
            double rate = boost ? alpha + 1.0 / (1.0 + O[row]) : alpha;
            double xr = X[row];
            double v = q0[row];
            q0[row] = v + (r0 - v) * xr * rate;
            v = q1[row];
            q1[row] = v + (r1 - v) * xr * rate;
        }
    } else if (n_p > 2) {
        double *rates = malloc((size_t)(n_rows ? n_rows : 1) * sizeof(double));
        if (!rates) { PyErr_NoMemory(); goto done; }
        for (Py_ssize_t row = 0; row < n_rows; row++)
            rates[row] = boost ? alpha + 1.0 / (1.0 + O[row]) : alpha;
        for (Py_ssize_t k = 0; k < k_n; k++) {
            if (!P[k]) continue;
            double rk = R[k], *qk = Q + k * n_rows;
            for (Py_ssize_t row = 0; row < n_rows; row++) {
                double qv = qk[row];
                qk[row] = qv + (rk - qv) * X[row] * rates[row];
            }
        }
        free(rates);
    }
done:
    PyBuffer_Release(&x); PyBuffer_Release(&q); PyBuffer_Release(&r);
    PyBuffer_Release(&present); PyBuffer_Release(&occ);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyObject *act_whole(PyObject *self, PyObject *args) {
    Py_buffer x, f, a, occ;
    Py_ssize_t n2;
    double gr, floor_;
    if (!PyArg_ParseTuple(args, "w*y*y*nddw*", &x, &f, &a, &n2, &gr, &floor_, &occ))
        return NULL;
    double *X = x.buf, *O = occ.buf;
    const double *F = f.buf, *A = a.buf;
    Py_ssize_t m = NF(f), n = NF(a);
    double *big_a = malloc((size_t)n2 * sizeof(double));
    if (!big_a) { PyErr_NoMemory(); goto done; }
    double nothing = 1.0;
    for (Py_ssize_t j = 0; j < n; j++) {
        big_a[j] = A[j];
        if (A[j] != 0.0) nothing = 0.0;
    }
    big_a[n] = nothing;
    big_a[n + 1] = 1.0;
    for (Py_ssize_t i = 0; i < m; i++) {
        double fi = F[i];
        size_t base = (size_t)i * (size_t)n2;
        for (Py_ssize_t j = 0; j < n2; j++) {
            size_t qi = base + (size_t)j;
            double v = X[qi] * gr;
            if (v < floor_) v = 0.0;
            double fresh = fi * big_a[j];
            if (fresh > v) v = fresh;
            X[qi] = v;
            O[qi] += v;
        }
    }
    free(big_a);
done:
    PyBuffer_Release(&x); PyBuffer_Release(&f); PyBuffer_Release(&a); PyBuffer_Release(&occ);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

/* outcomes_dense(out, td, occ, s, othr, n2): out is (n2, M) zeros, filled in place. */
static PyObject *outcomes_dense(PyObject *self, PyObject *args) {
    Py_buffer out, td, occ, s;
    double othr;
    Py_ssize_t n2;
    if (!PyArg_ParseTuple(args, "w*y*y*y*dn", &out, &td, &occ, &s, &othr, &n2)) return NULL;
    double *OUT = out.buf;
    const double *T = td.buf, *O = occ.buf, *S = s.buf;
    Py_ssize_t m = NF(s);
    for (Py_ssize_t i = 0; i < m; i++) {
        double so = S[i];
        if (!(so > othr) || so == 0.0) continue;
        for (Py_ssize_t j = 0; j < n2; j++) {
            Py_ssize_t row = i * n2 + j;
            double inv = 1.0 / (O[row] + 1.0);
            const double *tr = T + row * m;
            double *oj = OUT + j * m;
            for (Py_ssize_t k = 0; k < m; k++) {
                double v = so * (tr[k] * inv);
                if (v > oj[k]) oj[k] = v;
            }
        }
    }
    PyBuffer_Release(&out); PyBuffer_Release(&td); PyBuffer_Release(&occ); PyBuffer_Release(&s);
    Py_RETURN_NONE;
}

/* unc_rewards(unc, rewards, occ, s, q, max_rewards, zero_u, n2): unc and rewards are
 * (n2,) zeros, filled in place. */
static PyObject *unc_rewards(PyObject *self, PyObject *args) {
    Py_buffer unc, rew, occ, s, q;
    int max_rewards, zero_u;
    Py_ssize_t n2;
    if (!PyArg_ParseTuple(args, "w*w*y*y*y*ppn", &unc, &rew, &occ, &s, &q, &max_rewards,
                          &zero_u, &n2))
        return NULL;
    double *U = unc.buf, *RW = rew.buf;
    const double *O = occ.buf, *S = s.buf, *Q = q.buf;
    Py_ssize_t m = NF(s), n_rows = m * n2, k_n = n_rows ? NF(q) / n_rows : 0;
    double *acc = calloc((size_t)(n2 * k_n ? n2 * k_n : 1), sizeof(double));
    if (!acc) { PyErr_NoMemory(); goto done; }
    Py_ssize_t n_act = 0;
    double total = 0.0;
    for (Py_ssize_t i = 0; i < m; i++) {
        double si = S[i];
        if (si == 0.0) continue;
        int first = n_act == 0;
        n_act++;
        total = first ? si : total + si;
        for (Py_ssize_t j = 0; j < n2; j++) {
            Py_ssize_t row = i * n2 + j;
            if (!zero_u) {
                double u = si * (1.0 / (1.0 + O[row]));
                if (u > U[j]) U[j] = u;
            }
            for (Py_ssize_t k = 0; k < k_n; k++) {
                double v = si * Q[k * n_rows + row];
                double *a = acc + j * k_n + k;
                if (first || (max_rewards && v > *a)) *a = v;
                else if (!max_rewards) *a += v;
            }
        }
    }
    if (n_act != 0 && k_n != 0) {
        for (Py_ssize_t j = 0; j < n2; j++) {
            for (Py_ssize_t k = 0; k < k_n; k++) {
                double v;
                if (max_rewards) {
                    v = acc[j * k_n + k];
                    if (n_act < m && !(v >= 0.0)) v = 0.0;
                } else {
                    v = acc[j * k_n + k] / total;
                }
                RW[j] = k == 0 ? v : RW[j] + v;
            }
        }
    }
    free(acc);
done:
    PyBuffer_Release(&unc); PyBuffer_Release(&rew); PyBuffer_Release(&occ);
    PyBuffer_Release(&s); PyBuffer_Release(&q);
    if (PyErr_Occurred()) return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"transitions_dense", transitions_dense, METH_VARARGS, "eq (7), dense table"},
    {"rewards_whole", rewards_whole, METH_VARARGS, "eq (11)"},
    {"act_whole", act_whole, METH_VARARGS, "eq (5)-(6) and occurrences"},
    {"outcomes_dense", outcomes_dense, METH_VARARGS, "eq (7)-(8) into out"},
    {"unc_rewards", unc_rewards, METH_VARARGS, "eq (9)-(10), (12) into unc, rewards"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_fnc_ckernels", NULL, -1, methods};

PyMODINIT_FUNC PyInit__fnc_ckernels(void) { return PyModule_Create(&module); }
