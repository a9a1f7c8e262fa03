/* The cyclic CAN path's system calls and TPDO handling, compiled (optional: drivers/canopen402/cyclic_c.py).
 *
 * The same calls, in the same order, with the same results as the pure-Python path of
 * drivers/canopen402/driver.py (LegDrives._read, the SYNC and RPDO sends): what it removes is Python's
 * per-call and per-frame work, not a system call. Only the CPython C API and POSIX sockets; built by the
 * project's install with the system compiler (setup.py, optional: without it the Python path runs).
 *
 * Compiled with -ffp-contract=off: length = lmin + counts * mpc must round as Python's two operations do.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <math.h>
#include <poll.h>
#include <stdint.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>

#define FRAME_SIZE 16
#define MAX_BUSES 16

static long long now_ns(void) { /* time.perf_counter_ns on Linux: CLOCK_MONOTONIC */
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}

/* send_each(fds: tuple[int, ...], frames: tuple[bytearray, ...]) -> int
 * frames[i] (16 bytes) on fds[i], MSG_DONTWAIT; bit i of the result set when that send failed. */
static PyObject *send_each(PyObject *self, PyObject *args) {
    PyObject *fds, *frames;
    if (!PyArg_ParseTuple(args, "O!O!", &PyTuple_Type, &fds, &PyTuple_Type, &frames)) return NULL;
    Py_ssize_t n = PyTuple_GET_SIZE(fds);
    if (n != PyTuple_GET_SIZE(frames) || n > 62) {
        PyErr_SetString(PyExc_ValueError, "send_each: fds and frames differ in length (or more than 62)");
        return NULL;
    }
    unsigned long long failed = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        int fd = (int)PyLong_AsLong(PyTuple_GET_ITEM(fds, i));
        PyObject *f = PyTuple_GET_ITEM(frames, i);
        if (!PyByteArray_Check(f) || PyByteArray_GET_SIZE(f) < FRAME_SIZE) {
            PyErr_SetString(PyExc_TypeError, "send_each: frames are 16-byte bytearrays");
            return NULL;
        }
        if (send(fd, PyByteArray_AS_STRING(f), FRAME_SIZE, MSG_DONTWAIT) != FRAME_SIZE) failed |= 1ULL << i;
    }
    return PyLong_FromUnsignedLongLong(failed);
}

static int list_inc(PyObject *list, Py_ssize_t i) {
    long v = PyLong_AsLong(PyList_GET_ITEM(list, i));
    PyObject *o = PyLong_FromLong(v + 1);
    if (o == NULL) return -1;
    PyList_SetItem(list, i, o); /* steals o, releases the old item */
    return 0;
}

static int list_set(PyObject *list, Py_ssize_t i, PyObject *o) { /* steals o */
    if (o == NULL) return -1;
    PyList_SetItem(list, i, o);
    return 0;
}

/* read(ctx, late, pending) -> (pending, last_tpdo_ns or -1)
 * LegDrives._drain with a poll over every bus, and _read: poll(0); each readable bus is read (recv
 * MSG_DONTWAIT into ctx's rxbuf) while it owes TPDOs; a poll after each round, until one finds none or
 * MAX frames were taken. TPDOs are handled here; every other datagram goes to dispatch(b, n, late), a
 * state change to on_state(leg, old, new, sw), in frame order as in Python.
 * ctx: (fds, tables, rxbuf, statusword, counts, length, velocity, state, fresh, received, late_n, dup,
 *       owed, rx_errors, states, lmin, mpc, vscale, tpdo_dlc, max_frames, dispatch, on_state) */
static PyObject *read_frames(PyObject *self, PyObject *args) {
    PyObject *ctx;
    int late;
    long pending;
    if (!PyArg_ParseTuple(args, "O!pl", &PyTuple_Type, &ctx, &late, &pending)) return NULL;
    if (PyTuple_GET_SIZE(ctx) != 22) {
        PyErr_SetString(PyExc_ValueError, "read: ctx has 22 items");
        return NULL;
    }
    PyObject *fds = PyTuple_GET_ITEM(ctx, 0), *tables = PyTuple_GET_ITEM(ctx, 1), *rxbuf = PyTuple_GET_ITEM(ctx, 2);
    PyObject *statusword = PyTuple_GET_ITEM(ctx, 3), *counts_of = PyTuple_GET_ITEM(ctx, 4);
    PyObject *length = PyTuple_GET_ITEM(ctx, 5), *velocity = PyTuple_GET_ITEM(ctx, 6);
    PyObject *state = PyTuple_GET_ITEM(ctx, 7), *fresh = PyTuple_GET_ITEM(ctx, 8);
    PyObject *received = PyTuple_GET_ITEM(ctx, 9), *late_n = PyTuple_GET_ITEM(ctx, 10), *dup = PyTuple_GET_ITEM(ctx, 11);
    PyObject *owed = PyTuple_GET_ITEM(ctx, 12), *rx_errors = PyTuple_GET_ITEM(ctx, 13), *states = PyTuple_GET_ITEM(ctx, 14);
    double lmin = PyFloat_AsDouble(PyTuple_GET_ITEM(ctx, 15)), mpc = PyFloat_AsDouble(PyTuple_GET_ITEM(ctx, 16));
    double vscale = PyFloat_AsDouble(PyTuple_GET_ITEM(ctx, 17));
    long tpdo_dlc = PyLong_AsLong(PyTuple_GET_ITEM(ctx, 18)), left = PyLong_AsLong(PyTuple_GET_ITEM(ctx, 19));
    PyObject *dispatch = PyTuple_GET_ITEM(ctx, 20), *on_state = PyTuple_GET_ITEM(ctx, 21);
    if (PyErr_Occurred()) return NULL;
    Py_ssize_t nb = PyTuple_GET_SIZE(fds);
    if (nb > MAX_BUSES || !PyByteArray_Check(rxbuf) || PyByteArray_GET_SIZE(rxbuf) < FRAME_SIZE) {
        PyErr_SetString(PyExc_ValueError, "read: too many buses or a short rxbuf");
        return NULL;
    }
    struct pollfd pfd[MAX_BUSES];
    for (Py_ssize_t b = 0; b < nb; b++) {
        pfd[b].fd = (int)PyLong_AsLong(PyTuple_GET_ITEM(fds, b));
        pfd[b].events = POLLIN;
    }
    unsigned char *buf = (unsigned char *)PyByteArray_AS_STRING(rxbuf);
    long long last_ns = -1;
    if (poll(pfd, (nfds_t)nb, 0) <= 0) return Py_BuildValue("(lL)", pending, last_ns);
    for (;;) {
        for (Py_ssize_t b = 0; b < nb; b++) {
            if (!pfd[b].revents) continue; /* select.poll reports only fds with events, in this order */
            int fd = pfd[b].fd;
            PyObject *legs = PyTuple_GET_ITEM(tables, b);
            for (;;) {
                ssize_t n = recv(fd, buf, FRAME_SIZE, MSG_DONTWAIT);
                if (n < 0) {
                    if (errno == EAGAIN || errno == EWOULDBLOCK) break;
                    if (errno == EINTR) continue; /* as Python's recv_into retries */
                    if (list_inc(rx_errors, b) < 0) return NULL;
                    left--;
                    break;
                }
                left--;
                uint32_t cid;
                memcpy(&cid, buf, 4);
                PyObject *leg_o = NULL;
                if (n == FRAME_SIZE && buf[4] == tpdo_dlc) {
                    PyObject *key = PyLong_FromUnsignedLong(cid);
                    if (key == NULL) return NULL;
                    leg_o = PyDict_GetItemWithError(legs, key);
                    Py_DECREF(key);
                    if (leg_o == NULL && PyErr_Occurred()) return NULL;
                }
                if (leg_o == NULL) {
                    PyObject *r = PyObject_CallFunction(dispatch, "nnO", b, (Py_ssize_t)n, late ? Py_True : Py_False);
                    if (r == NULL) return NULL;
                    Py_DECREF(r);
                } else {
                    Py_ssize_t leg = PyLong_AsSsize_t(leg_o);
                    uint16_t sw;
                    int32_t counts;
                    int16_t vel;
                    memcpy(&sw, buf + 8, 2); /* little-endian host (checked by the Python side) */
                    memcpy(&counts, buf + 10, 4);
                    memcpy(&vel, buf + 14, 2);
                    if (list_set(statusword, leg, PyLong_FromLong(sw)) < 0) return NULL;
                    if (list_set(counts_of, leg, PyLong_FromLong(counts)) < 0) return NULL;
                    if (list_set(length, leg, PyFloat_FromDouble(lmin + (double)counts * mpc)) < 0) return NULL;
                    if (list_set(velocity, leg, PyFloat_FromDouble((double)vel * vscale)) < 0) return NULL;
                    PyObject *st = PyTuple_GET_ITEM(states, sw & 0x7F);
                    PyObject *old = PyList_GET_ITEM(state, leg);
                    if (st != old) {
                        Py_INCREF(old);
                        PyObject *r = PyObject_CallFunction(on_state, "nOOl", leg, old, st, (long)sw);
                        Py_DECREF(old);
                        if (r == NULL) return NULL;
                        Py_DECREF(r);
                    }
                    if (list_inc(received, leg) < 0) return NULL;
                    if (late) {
                        if (list_inc(late_n, leg) < 0) return NULL;
                    } else if (PyList_GET_ITEM(fresh, leg) == Py_True) {
                        if (list_inc(dup, leg) < 0) return NULL;
                    } else {
                        Py_INCREF(Py_True);
                        PyList_SetItem(fresh, leg, Py_True);
                        long ow = PyLong_AsLong(PyList_GET_ITEM(owed, b));
                        if (list_set(owed, b, PyLong_FromLong(ow - 1)) < 0) return NULL;
                        pending--;
                        if (!pending) last_ns = now_ns();
                    }
                }
                if (late || PyLong_AsLong(PyList_GET_ITEM(owed, b)) <= 0 || left <= 0) break;
            }
            if (left <= 0) return Py_BuildValue("(lL)", pending, last_ns);
        }
        if (poll(pfd, (nfds_t)nb, 0) <= 0) return Py_BuildValue("(lL)", pending, last_ns);
    }
}

/* write(ctx, volts) -> (failed bitmask, non-finite count)
 * LegDrives.write's per-leg loop and sends: the controlword from the target and the state (or the fault
 * reset edge), the voltage in mV rounded half-even as Python's round() and clamped to int16, 0 for a
 * non-finite volt or a drive not to be enabled; packed in place into each RPDO frame, then sent.
 * ctx: (target, reset, last_cw, state, cw_table, ENABLED, frames, fds, CW_FAULT_RESET, CW_DISABLE_VOLTAGE) */
static PyObject *write_rpdos(PyObject *self, PyObject *args) {
    PyObject *ctx, *volts;
    if (!PyArg_ParseTuple(args, "O!O", &PyTuple_Type, &ctx, &volts)) return NULL;
    if (PyTuple_GET_SIZE(ctx) != 10) {
        PyErr_SetString(PyExc_ValueError, "write: ctx has 10 items");
        return NULL;
    }
    PyObject *target = PyTuple_GET_ITEM(ctx, 0), *reset = PyTuple_GET_ITEM(ctx, 1), *last = PyTuple_GET_ITEM(ctx, 2);
    PyObject *state = PyTuple_GET_ITEM(ctx, 3), *table = PyTuple_GET_ITEM(ctx, 4), *enabled = PyTuple_GET_ITEM(ctx, 5);
    PyObject *frames = PyTuple_GET_ITEM(ctx, 6), *fds = PyTuple_GET_ITEM(ctx, 7);
    long cw_reset = PyLong_AsLong(PyTuple_GET_ITEM(ctx, 8)), cw_disable = PyLong_AsLong(PyTuple_GET_ITEM(ctx, 9));
    Py_ssize_t n = PyTuple_GET_SIZE(frames);
    if (n > 62 || PyTuple_GET_SIZE(fds) != n) {
        PyErr_SetString(PyExc_ValueError, "write: frames and fds differ (or more than 62)");
        return NULL;
    }
    long nan = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        PyObject *t = PyList_GET_ITEM(target, i);
        long cw;
        if (PyList_GET_ITEM(reset, i) == Py_True) {
            long prev = PyLong_AsLong(PyList_GET_ITEM(last, i));
            if (prev & cw_reset) {
                cw = cw_disable; /* give the drive a rising edge next time */
            } else {
                cw = cw_reset;
                Py_INCREF(Py_False);
                PyList_SetItem(reset, i, Py_False);
            }
        } else {
            Py_ssize_t ti = PyNumber_AsSsize_t(t, NULL), si = PyNumber_AsSsize_t(PyList_GET_ITEM(state, i), NULL);
            if (PyErr_Occurred()) return NULL;
            PyObject *row = PyTuple_GetItem(table, ti);
            PyObject *c = row == NULL ? NULL : PyTuple_GetItem(row, si);
            if (c == NULL) return NULL;
            cw = PyLong_AsLong(c);
        }
        long mv = 0;
        if (t == enabled) {
            PyObject *vo = PySequence_GetItem(volts, i);
            if (vo == NULL) return NULL;
            double v = PyFloat_AsDouble(vo);
            Py_DECREF(vo);
            if (v == -1.0 && PyErr_Occurred()) return NULL;
            if (!isfinite(v)) {
                nan++; /* NaN or +-inf from upstream: never on the wire */
            } else {
                double r = nearbyint(v * 1000.0); /* round half to even, as round() */
                mv = r > 32767.0 ? 32767 : r < -32768.0 ? -32768 : (long)r;
            }
        }
        PyObject *f = PyTuple_GET_ITEM(frames, i);
        if (!PyByteArray_Check(f) || PyByteArray_GET_SIZE(f) < FRAME_SIZE) {
            PyErr_SetString(PyExc_TypeError, "write: frames are 16-byte bytearrays");
            return NULL;
        }
        unsigned char *p = (unsigned char *)PyByteArray_AS_STRING(f);
        uint16_t cw16 = (uint16_t)cw;
        int16_t mv16 = (int16_t)mv;
        memcpy(p + 8, &cw16, 2); /* "<Hh" on a little-endian host */
        memcpy(p + 10, &mv16, 2);
        if (list_set(last, i, PyLong_FromLong(cw)) < 0) return NULL;
    }
    unsigned long long failed = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        int fd = (int)PyLong_AsLong(PyTuple_GET_ITEM(fds, i));
        if (send(fd, PyByteArray_AS_STRING(PyTuple_GET_ITEM(frames, i)), FRAME_SIZE, MSG_DONTWAIT) != FRAME_SIZE)
            failed |= 1ULL << i;
    }
    return Py_BuildValue("(Kl)", failed, nan);
}

static PyMethodDef methods[] = {
    {"write", write_rpdos, METH_VARARGS, "write(ctx, volts) -> (bitmask of the sends that failed, non-finite count)"},
    {"send_each", send_each, METH_VARARGS, "send_each(fds, frames) -> bitmask of the sends that failed"},
    {"read", read_frames, METH_VARARGS, "read(ctx, late, pending) -> (pending, last_tpdo_ns or -1)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cyclic", "The cyclic CAN path, compiled.", -1, methods};

PyMODINIT_FUNC PyInit__cyclic(void) { return PyModule_Create(&module); }
