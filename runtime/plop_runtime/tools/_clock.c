/* The clock a core really runs at, for plop-bench's roofline: a chain of dependent integer adds retires
 * one add per cycle on every x86-64 core (Intel since Nehalem, AMD since K8), so the chain's length over
 * its wall time is the core's clock while it spins. No perf counters and no privileges are needed, and
 * virtual machines (whose /proc/cpuinfo shows the nominal TSC clock) are measured like bare metal.
 * Built optionally by runtime/setup.py; on other architectures spin() raises NotImplementedError. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

static PyObject *spin(PyObject *self, PyObject *args) {
    long long rounds;
    if (!PyArg_ParseTuple(args, "L", &rounds))
        return NULL;
    if (rounds < 1) {
        PyErr_SetString(PyExc_ValueError, "spin: rounds must be >= 1");
        return NULL;
    }
#if defined(__x86_64__)
    unsigned long long x = 0;
    Py_BEGIN_ALLOW_THREADS
    for (long long i = 0; i < rounds; i++) {
        /* 16 adds, each depending on the one before: 16 cycles per round; the loop's own counter,
         * compare and branch run beside the chain. */
        __asm__ volatile(
            "add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\t"
            "add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\t"
            "add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\t"
            "add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0"
            : "+r"(x));
    }
    Py_END_ALLOW_THREADS
    return PyLong_FromUnsignedLongLong(x);
#else
    PyErr_SetString(PyExc_NotImplementedError, "spin: the dependent-add clock probe is written for x86-64 only");
    return NULL;
#endif
}

static PyMethodDef methods[] = {
    {"spin", spin, METH_VARARGS,
     "spin(rounds) -> adds: run rounds x 16 dependent integer adds (16 cycles a round on x86-64), GIL released."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_clock", "Dependent-add clock probe.", -1, methods};

PyMODINIT_FUNC PyInit__clock(void) { return PyModule_Create(&module); }
