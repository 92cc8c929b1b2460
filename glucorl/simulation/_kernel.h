/* CPU fast path of glucorl.simulation.model: the same equations, eating model and RK4
 * scheme, fused over a whole chunk of minutes so the state stays in cache.
 *
 * model.py is the specification; this file must stay equal to it (tests hold the two
 * within 1e-9 mg/dL in float64). Included twice by _kernel.c, with REAL = double and
 * REAL = float. Layout is component-major: x[s * B + i] is state s of row i.
 *
 * Parameters, in PARAM_NAMES order (model.py), p[j * B + i]. TILE and PARALLEL_TILES come
 * from _kernel.c. */

static void FN(deriv)(int n, REAL (*x)[TILE], REAL (*dx)[TILE], const REAL *cho,
                      const REAL *ins, const REAL *dbar, const REAL *const *p) {
    const REAL *BW = p[0], *kabs = p[1], *kmax = p[2], *kmin = p[3], *b = p[4], *d = p[5],
               *f = p[6], *kp1 = p[7], *kp2 = p[8], *kp3 = p[9], *Fsnc = p[10], *ke1 = p[11],
               *ke2 = p[12], *k1 = p[13], *k2 = p[14], *Vm0 = p[15], *Vmx = p[16], *Km0 = p[17],
               *m1 = p[18], *m2 = p[19], *m4 = p[20], *m30 = p[21], *ka1 = p[22], *ka2 = p[23],
               *kd = p[24], *Vi = p[25], *p2u = p[26], *Ib = p[27], *ki = p[28], *ksc = p[29];
#pragma omp simd
    for (int i = 0; i < n; i++) {
        REAL x0 = x[0][i], x1 = x[1][i], x2 = x[2][i], x3 = x[3][i], x4 = x[4][i], x5 = x[5][i],
             x6 = x[6][i], x7 = x[7][i], x8 = x[8][i], x9 = x[9][i], x10 = x[10][i],
             x11 = x[11][i], x12 = x[12][i];
        REAL qsto = x0 + x1;
        REAL db = dbar[i];
        int has_meal = db > 0;
        REAL safe = has_meal ? db : (REAL)1;
        REAL aa = (REAL)5 / ((REAL)2 * safe * ((REAL)1 - b[i]));
        REAL cc = (REAL)5 / ((REAL)2 * safe * d[i]);
        REAL kg = kmin[i] + (kmax[i] - kmin[i]) / (REAL)2 *
                  (TANH(aa * (qsto - b[i] * safe)) - TANH(cc * (qsto - d[i] * safe)) + (REAL)2);
        REAL kgut = has_meal ? kg : kmax[i];
        dx[0][i] = -kmax[i] * x0 + cho[i] * (REAL)1000;
        dx[1][i] = kmax[i] * x0 - kgut * x1;
        dx[2][i] = kgut * x1 - kabs[i] * x2;
        REAL ra = f[i] * kabs[i] * x2 / BW[i];
        REAL egp = kp1[i] - kp2[i] * x3 - kp3[i] * x8;
        egp = egp > 0 ? egp : (REAL)0;
        REAL et = x3 > ke2[i] ? ke1[i] * (x3 - ke2[i]) : (REAL)0;
        REAL d3 = egp + ra - Fsnc[i] - et - k1[i] * x3 + k2[i] * x4;
        REAL uid = (Vm0[i] + Vmx[i] * x6) * x4 / (Km0[i] + x4);
        REAL d4 = -uid + k1[i] * x3 - k2[i] * x4;
        REAL d5 = -(m2[i] + m4[i]) * x5 + m1[i] * x9 + ka1[i] * x10 + ka2[i] * x11;
        REAL it = x5 / Vi[i];
        dx[6][i] = -p2u[i] * x6 + p2u[i] * (it - Ib[i]);
        dx[7][i] = -ki[i] * (x7 - it);
        dx[8][i] = -ki[i] * (x8 - x7);
        REAL d9 = -(m1[i] + m30[i]) * x9 + m2[i] * x5;
        REAL d10 = ins[i] * (REAL)6000 / BW[i] - (ka1[i] + kd[i]) * x10;
        REAL d11 = kd[i] * x10 - ka2[i] * x11;
        REAL d12 = -ksc[i] * x12 + ksc[i] * x3;
        dx[3][i] = x3 >= 0 ? d3 : (REAL)0;
        dx[4][i] = x4 >= 0 ? d4 : (REAL)0;
        dx[5][i] = x5 >= 0 ? d5 : (REAL)0;
        dx[9][i] = x9 >= 0 ? d9 : (REAL)0;
        dx[10][i] = x10 >= 0 ? d10 : (REAL)0;
        dx[11][i] = x11 >= 0 ? d11 : (REAL)0;
        dx[12][i] = x12 >= 0 ? d12 : (REAL)0;
    }
}

/* Advance `minutes` simulator minutes for all B rows.
 *   x        [13][B]  state, updated in place
 *   eat      [4][B]   plate (g), last_cho (g/min), last_qsto (mg), last_food (g); in place
 *   params   [31][B]
 *   meal     [minutes][B]  grams put on the plate at the start of each minute
 *   insulin  [minutes][B]  U/min over each minute
 *   bg_out   [minutes][B]  Gsub (mg/dL) after each minute
 *   cho_out  [minutes][B]  grams eaten in each minute (g/min)
 *   dbar_scale  1000 (simglucose 0.2.11) or 1 (the paper's code)
 *   threads  OpenMP threads for batches of at least PARALLEL_TILES tiles. Each tile is one
 *            thread's, so results do not depend on it; tiles are handed out a few at a time,
 *            so a thread the OS puts aside on a busy machine holds up little. */
void FN(glucorl_advance)(long B, int minutes, int substeps, REAL dbar_scale, REAL *x, REAL *eat,
                         const REAL *params, const REAL *meal, const REAL *insulin,
                         REAL *bg_out, REAL *cho_out, int threads) {
    long ntiles = (B + TILE - 1) / TILE;
#pragma omp parallel for schedule(dynamic, 4) num_threads(threads) if (ntiles >= PARALLEL_TILES)
    for (long t = 0; t < ntiles; t++) {
        long i0 = t * TILE;
        int n = (int)((B - i0) < TILE ? (B - i0) : TILE);
        REAL xs[13][TILE], xt[13][TILE], acc[13][TILE], k[13][TILE];
        REAL cho[TILE], ins[TILE], dbar[TILE];
        const REAL *p[31];
        for (int j = 0; j < 31; j++) p[j] = params + (long)j * B + i0;
        const REAL *Vg = params + 30L * B + i0;
        REAL *plate = eat + i0, *last_cho = eat + B + i0, *last_qsto = eat + 2 * B + i0,
             *last_food = eat + 3 * B + i0;
        for (int s = 0; s < 13; s++)
            for (int i = 0; i < n; i++) xs[s][i] = x[s * B + i0 + i];
        const REAL h = (REAL)1 / (REAL)substeps;
        for (int m = 0; m < minutes; m++) {
            const REAL *meal_m = meal + (long)m * B + i0, *ins_m = insulin + (long)m * B + i0;
            for (int i = 0; i < n; i++) {  /* eating model of simglucose */
                REAL pl = plate[i] + meal_m[i];
                REAL c = pl > 0 ? (pl < (REAL)5 ? pl : (REAL)5) : (REAL)0;
                pl = pl - c;
                plate[i] = pl > 0 ? pl : (REAL)0;
                if (c > 0 && last_cho[i] <= 0) {
                    last_qsto[i] = xs[0][i] + xs[1][i];
                    last_food[i] = 0;
                }
                last_food[i] += c;
                last_cho[i] = c;
                cho[i] = c;
                ins[i] = ins_m[i];
                dbar[i] = last_qsto[i] + dbar_scale * last_food[i];
            }
            for (int q = 0; q < substeps; q++) {
                FN(deriv)(n, xs, k, cho, ins, dbar, p);
                for (int s = 0; s < 13; s++)
#pragma omp simd
                    for (int i = 0; i < n; i++) {
                        acc[s][i] = k[s][i];
                        xt[s][i] = xs[s][i] + (REAL)0.5 * h * k[s][i];
                    }
                FN(deriv)(n, xt, k, cho, ins, dbar, p);
                for (int s = 0; s < 13; s++)
#pragma omp simd
                    for (int i = 0; i < n; i++) {
                        acc[s][i] += (REAL)2 * k[s][i];
                        xt[s][i] = xs[s][i] + (REAL)0.5 * h * k[s][i];
                    }
                FN(deriv)(n, xt, k, cho, ins, dbar, p);
                for (int s = 0; s < 13; s++)
#pragma omp simd
                    for (int i = 0; i < n; i++) {
                        acc[s][i] += (REAL)2 * k[s][i];
                        xt[s][i] = xs[s][i] + h * k[s][i];
                    }
                FN(deriv)(n, xt, k, cho, ins, dbar, p);
                for (int s = 0; s < 13; s++)
#pragma omp simd
                    for (int i = 0; i < n; i++)
                        xs[s][i] += h / (REAL)6 * (acc[s][i] + k[s][i]);
            }
            REAL *bg_m = bg_out + (long)m * B + i0, *cho_m = cho_out + (long)m * B + i0;
            for (int i = 0; i < n; i++) {
                bg_m[i] = xs[12][i] / Vg[i];
                cho_m[i] = cho[i];
            }
        }
        for (int s = 0; s < 13; s++)
            for (int i = 0; i < n; i++) x[s * B + i0 + i] = xs[s][i];
    }
}
