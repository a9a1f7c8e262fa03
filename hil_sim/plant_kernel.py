"""StewartPlant.advance compiled with numba (the `hil-sim[fast]` extra), bit for bit the Python plant.

The same IEEE operations in the same order as hil_sim.plant's generated ``_block`` and its
``_refresh`` / ``_rotate`` / ``_orthonormalise`` (no fastmath, so no reassociation or fused
multiply-add; sqrt/sin/cos are the C library's, as CPython's math module uses): the lockstep runs
give the same telemetry with or without numba (tests/test_plant.py compares them state for state).
Without numba, ``AVAILABLE`` is False and the plant stays pure Python.

The plant's whole state travels in one flat float64 array (layout below, ``pack``/``unpack`` in
hil_sim.plant); constants in another; contact objects as rows (cx, cy, cz, surface, K, C).
"""

from __future__ import annotations

import math
from typing import Any

try:  # optional: hil-sim[fast]
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - the fallback is the pure-Python plant
    AVAILABLE = False

    def njit(*_a: Any, **_k: Any) -> Any:
        return lambda f: f


# state layout (offsets into the flat array)
P, R, XI, I, VOLTS, EN, BRAKE, DIRECT, EXT = 0, 3, 12, 18, 24, 30, 36, 42, 48
L, LD, F, ROWS, LDL, U, WC, M, ARMS, NREF = 54, 60, 66, 72, 108, 144, 150, 156, 192, 210
STATE_SIZE = 211
# constants layout
C_TOP, C_BASE, C_MASS, C_COM, C_INERTIA, C_LEGMASS, C_LEGWEIGHT, C_GRAVITY, C_TOPSUM, C_TOOL = (
    0, 18, 36, 37, 40, 43, 44, 45, 46, 49)
C_RA, C_KF, C_KE, C_BD, C_ILIM, C_LOSS, C_GEAR, C_WS, C_KB, C_CB, C_LMIN, C_LMAX, C_KS, C_CS = range(52, 66)
CONST_SIZE = 66


@njit(cache=True)
def _rotate(s, phx, phy, phz):  # noqa: ANN001, ANN202
    th2 = phx * phx + phy * phy + phz * phz
    if th2 < 1e-30:
        return
    th = math.sqrt(th2)
    sn = math.sin(th) / th
    q = (1.0 - math.cos(th)) / th2
    e0 = 1.0 - q * (phy * phy + phz * phz)
    e4 = 1.0 - q * (phx * phx + phz * phz)
    e8 = 1.0 - q * (phx * phx + phy * phy)
    e1 = -sn * phz + q * phx * phy
    e3 = sn * phz + q * phx * phy
    e2 = sn * phy + q * phx * phz
    e6 = -sn * phy + q * phx * phz
    e5 = -sn * phx + q * phy * phz
    e7 = sn * phx + q * phy * phz
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = (s[R], s[R + 1], s[R + 2], s[R + 3], s[R + 4], s[R + 5], s[R + 6],
                                          s[R + 7], s[R + 8])
    s[R] = e0 * r0 + e1 * r3 + e2 * r6
    s[R + 1] = e0 * r1 + e1 * r4 + e2 * r7
    s[R + 2] = e0 * r2 + e1 * r5 + e2 * r8
    s[R + 3] = e3 * r0 + e4 * r3 + e5 * r6
    s[R + 4] = e3 * r1 + e4 * r4 + e5 * r7
    s[R + 5] = e3 * r2 + e4 * r5 + e5 * r8
    s[R + 6] = e6 * r0 + e7 * r3 + e8 * r6
    s[R + 7] = e6 * r1 + e7 * r4 + e8 * r7
    s[R + 8] = e6 * r2 + e7 * r5 + e8 * r8


@njit(cache=True)
def _orthonormalise(s):  # noqa: ANN001, ANN202
    a0, a1, a2 = s[R], s[R + 3], s[R + 6]
    n0 = 1.0 / math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    a0, a1, a2 = a0 * n0, a1 * n0, a2 * n0
    b0, b1, b2 = s[R + 1], s[R + 4], s[R + 7]
    d = a0 * b0 + a1 * b1 + a2 * b2
    b0, b1, b2 = b0 - d * a0, b1 - d * a1, b2 - d * a2
    n1 = 1.0 / math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    b0, b1, b2 = b0 * n1, b1 * n1, b2 * n1
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    s[R], s[R + 1], s[R + 2] = a0, b0, c0
    s[R + 3], s[R + 4], s[R + 5] = a1, b1, c1
    s[R + 6], s[R + 7], s[R + 8] = a2, b2, c2


@njit(cache=True)
def _refresh_rest(s, c):  # noqa: ANN001, ANN202, C901, PLR0915
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = (s[R], s[R + 1], s[R + 2], s[R + 3], s[R + 4], s[R + 5], s[R + 6],
                                          s[R + 7], s[R + 8])
    px, py, pz = s[P], s[P + 1], s[P + 2]
    vx, vy, vz, wx, wy, wz = s[XI], s[XI + 1], s[XI + 2], s[XI + 3], s[XI + 4], s[XI + 5]
    ww = wx * wx + wy * wy + wz * wz
    ma = c[C_LEGMASS]
    s0 = s1 = s2 = s3 = s4 = s5 = 0.0
    for k in range(6):
        tx, ty, tz = c[C_TOP + 3 * k], c[C_TOP + 3 * k + 1], c[C_TOP + 3 * k + 2]
        bx, by, bz = c[C_BASE + 3 * k], c[C_BASE + 3 * k + 1], c[C_BASE + 3 * k + 2]
        ax = r0 * tx + r1 * ty + r2 * tz
        ay = r3 * tx + r4 * ty + r5 * tz
        az = r6 * tx + r7 * ty + r8 * tz
        lx, ly, lz = ax + px - bx, ay + py - by, az + pz - bz
        length = math.sqrt(lx * lx + ly * ly + lz * lz)
        inv = 1.0 / length
        nx, ny, nz = lx * inv, ly * inv, lz * inv
        mx, my, mz = ay * nz - az * ny, az * nx - ax * nz, ax * ny - ay * nx
        ld = nx * vx + ny * vy + nz * vz + mx * wx + my * wy + mz * wz
        s[L + k] = length
        s[ARMS + 3 * k], s[ARMS + 3 * k + 1], s[ARMS + 3 * k + 2] = ax, ay, az
        o = ROWS + 6 * k
        s[o], s[o + 1], s[o + 2], s[o + 3], s[o + 4], s[o + 5] = nx, ny, nz, mx, my, mz
        s[LD + k] = ld
        sx, sy, sz = vx + wy * az - wz * ay, vy + wz * ax - wx * az, vz + wx * ay - wy * ax
        f = ma * (
            (nx * wx + ny * wy + nz * wz) * (wx * ax + wy * ay + wz * az) - ww * (nx * ax + ny * ay + nz * az)
            + (sx * sx + sy * sy + sz * sz - ld * ld) * inv
        )
        s0 += f * nx
        s1 += f * ny
        s2 += f * nz
        s3 += f * mx
        s4 += f * my
        s5 += f * mz
    m = c[C_MASS]
    cx, cy, cz = c[C_COM], c[C_COM + 1], c[C_COM + 2]
    c0, c1, c2 = r0 * cx + r1 * cy + r2 * cz, r3 * cx + r4 * cy + r5 * cz, r6 * cx + r7 * cy + r8 * cz
    i1, i2, i3 = c[C_INERTIA], c[C_INERTIA + 1], c[C_INERTIA + 2]
    iw0 = r0 * r0 * i1 + r1 * r1 * i2 + r2 * r2 * i3
    iw1 = r0 * r3 * i1 + r1 * r4 * i2 + r2 * r5 * i3
    iw2 = r0 * r6 * i1 + r1 * r7 * i2 + r2 * r8 * i3
    iw3 = r3 * r0 * i1 + r4 * r1 * i2 + r5 * r2 * i3
    iw4 = r3 * r3 * i1 + r4 * r4 * i2 + r5 * r5 * i3
    iw5 = r3 * r6 * i1 + r4 * r7 * i2 + r5 * r8 * i3
    iw6 = r6 * r0 * i1 + r7 * r1 * i2 + r8 * r2 * i3
    iw7 = r6 * r3 * i1 + r7 * r4 * i2 + r8 * r5 * i3
    iw8 = r6 * r6 * i1 + r7 * r7 * i2 + r8 * r8 * i3
    cc = c0 * c0 + c1 * c1 + c2 * c2
    mc0, mc1, mc2 = m * c0, m * c1, m * c2
    # plate mass matrix (hil_sim.plant._refresh_rest's `plate`), row-major into M
    mm = s[M:M + 36]
    mm[0], mm[1], mm[2], mm[3], mm[4], mm[5] = m, 0.0, 0.0, 0.0, mc2, -mc1
    mm[6], mm[7], mm[8], mm[9], mm[10], mm[11] = 0.0, m, 0.0, -mc2, 0.0, mc0
    mm[12], mm[13], mm[14], mm[15], mm[16], mm[17] = 0.0, 0.0, m, mc1, -mc0, 0.0
    mm[18], mm[19], mm[20] = 0.0, -mc2, mc1
    mm[21], mm[22], mm[23] = iw0 - mc0 * c0 + m * cc, iw1 - mc0 * c1, iw2 - mc0 * c2
    mm[24], mm[25], mm[26] = mc2, 0.0, -mc0
    mm[27], mm[28], mm[29] = iw3 - mc1 * c0, iw4 - mc1 * c1 + m * cc, iw5 - mc1 * c2
    mm[30], mm[31], mm[32] = -mc1, mc0, 0.0
    mm[33], mm[34], mm[35] = iw6 - mc2 * c0, iw7 - mc2 * c1, iw8 - mc2 * c2 + m * cc
    # + ma J^T J (hil_sim.plant._plus_scaled_gram): each (a <= b) dot once, mirrored
    for a in range(6):
        for b in range(a, 6):
            dot = s[ROWS + a] * s[ROWS + b]
            for k in range(1, 6):
                dot = dot + s[ROWS + 6 * k + a] * s[ROWS + 6 * k + b]
            g = ma * dot
            if a == b:
                mm[6 * a + a] = mm[6 * a + a] + g
            else:
                mm[6 * a + b] = mm[6 * a + b] + g
                mm[6 * b + a] = mm[6 * b + a] + g
    # LDL^T (hil_sim.plant.ldl_factor6): L below the diagonal in LDL, 1/d in U; d kept locally
    d = [0.0] * 6
    for j in range(6):
        dj = mm[6 * j + j]
        for k in range(j):
            lj = s[LDL + 6 * j + k]
            dj = dj - lj * lj * d[k]
        d[j] = dj
        uj = 1.0 / dj
        s[U + j] = uj
        for i in range(j + 1, 6):
            v = mm[6 * i + j]
            for k in range(j):
                v = v - s[LDL + 6 * i + k] * s[LDL + 6 * j + k] * d[k]
            s[LDL + 6 * i + j] = v * uj
    ux, uy, uz = wy * c2 - wz * c1, wz * c0 - wx * c2, wx * c1 - wy * c0
    qx, qy, qz = m * (wy * uz - wz * uy), m * (wz * ux - wx * uz), m * (wx * uy - wy * ux)
    hx = iw0 * wx + iw1 * wy + iw2 * wz
    hy = iw3 * wx + iw4 * wy + iw5 * wz
    hz = iw6 * wx + iw7 * wy + iw8 * wz
    # gravity (hil_sim.plant._gravity_wrench)
    tsx, tsy, tsz = c[C_TOPSUM], c[C_TOPSUM + 1], c[C_TOPSUM + 2]
    mg, lw = c[C_MASS] * c[C_GRAVITY], c[C_LEGWEIGHT]
    gax = mg * (r0 * cx + r1 * cy + r2 * cz) + lw * (r0 * tsx + r1 * tsy + r2 * tsz)
    gay = mg * (r3 * cx + r4 * cy + r5 * cz) + lw * (r3 * tsx + r4 * tsy + r5 * tsz)
    g2 = -(mg + 6.0 * lw)
    s[WC] = 0.0 - qx - s0
    s[WC + 1] = 0.0 - qy - s1
    s[WC + 2] = g2 - qz - s2
    s[WC + 3] = -gay - (wy * hz - wz * hy + c1 * qz - c2 * qy) - s3
    s[WC + 4] = gax - (wz * hx - wx * hz + c2 * qx - c0 * qz) - s4
    s[WC + 5] = 0.0 - (wx * hy - wy * hx + c0 * qy - c1 * qx) - s5


@njit(cache=True)
def _block(s, c, objs, h, decay, count):  # noqa: ANN001, ANN202, C901, PLR0912, PLR0915
    ra = c[C_RA]
    kf, kr, bd, ilim = c[C_KF], c[C_KE] / ra, c[C_BD], c[C_ILIM]
    loss, gws = c[C_LOSS], c[C_GEAR] / c[C_WS]
    kb, cb = c[C_KB], c[C_CB]
    lmin, lmax, ks, cs = c[C_LMIN], c[C_LMAX], c[C_KS], c[C_CS]
    gdec = 1.0 - decay
    tx, ty, tz = c[C_TOOL], c[C_TOOL + 1], c[C_TOOL + 2]
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = (s[R], s[R + 1], s[R + 2], s[R + 3], s[R + 4], s[R + 5], s[R + 6],
                                          s[R + 7], s[R + 8])
    e0, e1, e2, e3, e4, e5 = s[EXT], s[EXT + 1], s[EXT + 2], s[EXT + 3], s[EXT + 4], s[EXT + 5]
    has_ext = e0 != 0.0 or e1 != 0.0 or e2 != 0.0 or e3 != 0.0 or e4 != 0.0 or e5 != 0.0
    ncontacts = objs.shape[0]
    vr = [s[VOLTS + k] / ra for k in range(6)]
    lg = [s[L + k] for k in range(6)]
    dd = [s[LD + k] for k in range(6)]
    cur = [s[I + k] for k in range(6)]
    ff = [0.0] * 6
    rr = [0.0] * 6
    y = [0.0] * 6
    x = [0.0] * 6
    v = [s[XI + k] for k in range(6)]
    px, py, pz = s[P], s[P + 1], s[P + 2]
    phx = phy = phz = 0.0
    for _ in range(count):
        for k in range(6):
            dk = dd[k]
            if s[EN + k] != 0.0:
                ik = cur[k] * decay + (vr[k] - kr * dk) * gdec
                if ik > ilim:
                    ik = ilim
                elif ik < -ilim:
                    ik = -ilim
                cur[k] = ik
                fm = kf * ik
                if loss > 0.0:
                    xs = dk * gws
                    xs = 1.0 if xs > 1.0 else (-1.0 if xs < -1.0 else xs)
                    fm -= loss * (fm if fm > 0.0 else -fm) * xs
                fk = fm - bd * dk + s[DIRECT + k]
            else:
                fk = s[DIRECT + k] - bd * dk - kb * (lg[k] - s[BRAKE + k]) - cb * dk
            lk = lg[k]
            if lk < lmin:
                stop = ks * (lmin - lk) - cs * dk
                if stop > 0.0:
                    fk += stop
            elif lk > lmax:
                stop = -ks * (lk - lmax) - cs * dk
                if stop < 0.0:
                    fk += stop
            ff[k] = fk
        for col in range(6):
            acc = s[WC + col]
            for k in range(6):
                acc = acc + s[ROWS + 6 * k + col] * ff[k]
            rr[col] = acc
        if ncontacts:  # hil_sim.contact.ContactSet.evaluate
            fz_sum = tx_sum = ty_sum = 0.0
            wx, wy = v[3], v[4]
            for o in range(ncontacts):
                cx, cy, cz, surface, stiff, damp = objs[o, 0], objs[o, 1], objs[o, 2], objs[o, 3], objs[o, 4], \
                    objs[o, 5]
                ax = r0 * cx + r1 * cy + r2 * cz
                ay = r3 * cx + r4 * cy + r5 * cz
                az = r6 * cx + r7 * cy + r8 * cz
                if phx != 0.0 or phy != 0.0 or phz != 0.0:
                    ax, ay, az = ax + phy * az - phz * ay, ay + phz * ax - phx * az, az + phx * ay - phy * ax
                pen = pz + az - surface
                if pen <= 0.0:
                    continue
                vz = v[2] + wx * ay - wy * ax
                push = stiff * pen + damp * vz
                if push <= 0.0:
                    continue
                fz = -push
                fz_sum += fz
                tx_sum += ay * fz
                ty_sum -= ax * fz
            rr[2] += fz_sum
            rr[3] += tx_sum
            rr[4] += ty_sum
        if has_ext:
            ax = r0 * tx + r1 * ty + r2 * tz
            ay = r3 * tx + r4 * ty + r5 * tz
            az = r6 * tx + r7 * ty + r8 * tz
            ax, ay, az = ax + phy * az - phz * ay, ay + phz * ax - phx * az, az + phx * ay - phy * ax
            rr[0] += e0
            rr[1] += e1
            rr[2] += e2
            rr[3] += e3 + ay * e2 - az * e1
            rr[4] += e4 + az * e0 - ax * e2
            rr[5] += e5 + ax * e1 - ay * e0
        for i in range(6):  # L y = r, then x = D^-1 y - L^T x
            yi = rr[i]
            for j in range(i):
                yi = yi - s[LDL + 6 * i + j] * y[j]
            y[i] = yi
        for i in range(5, -1, -1):
            xi = y[i] * s[U + i]
            for j in range(i + 1, 6):
                xi = xi - s[LDL + 6 * j + i] * x[j]
            x[i] = xi
        for col in range(6):
            v[col] += h * x[col]
        px += h * v[0]
        py += h * v[1]
        pz += h * v[2]
        phx += h * v[3]
        phy += h * v[4]
        phz += h * v[5]
        for k in range(6):
            o = ROWS + 6 * k
            dk = s[o] * v[0]
            for col in range(1, 6):
                dk = dk + s[o + col] * v[col]
            dd[k] = dk
            lg[k] += h * dk
    for k in range(6):
        s[L + k] = lg[k]
        s[LD + k] = dd[k]
        s[I + k] = cur[k]
        s[F + k] = ff[k]
        s[XI + k] = v[k]
    s[P], s[P + 1], s[P + 2] = px, py, pz
    _rotate(s, phx, phy, phz)


@njit(cache=True)
def advance(s, c, objs, h, decay, n, every):  # noqa: ANN001, ANN201
    """hil_sim.plant.StewartPlant.advance's loop: blocks of `every` sub-steps, each followed by a refresh."""
    done = 0
    while done < n:
        block = min(every, n - done)
        _block(s, c, objs, h, decay, block)
        done += block
        s[NREF] += 1.0
        if int(s[NREF]) % 64 == 0:
            _orthonormalise(s)
        _refresh_rest(s, c)
