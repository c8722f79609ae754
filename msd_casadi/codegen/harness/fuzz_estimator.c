/* Randomised harness for the generated estimator API.
 *
 *   fuzz_estimator [SEED [ROUNDS]]        (defaults 1 and 300)
 *
 * Deterministic: its own xorshift64* generator, seeded from argv, so a
 * failure is reproduced by rerunning with the printed seed.  Each round
 * configures an estimator (after a volley of bad configurations) and feeds
 * it a few hundred to a few thousand samples drawn from one of several
 * signal families: a simulated spring-mass chain, noise, constants, steps,
 * and a "wild" mix of zeros, denormals, the smallest and largest finite
 * numbers, 1e+-30 (float) or 1e+-300 (double) magnitudes and huge jumps;
 * NaN and +-Inf are injected at random positions, pointers are NULL now and
 * then, and restart, reset, set_min_rcond (good and bad values), set_hold
 * and re-initialisation happen at random times.
 *
 * Checked after every call:
 *   - BAD_INPUT is returned exactly when a setting is non-finite or out of
 *     range or a pointer is NULL, and the estimator struct is then
 *     byte-identical to before the call (memcmp against a copy);
 *   - a sample with NaN or Inf is a dropped sample (gap policy): update
 *     returns the reporting status, the dropped count grows by one and the
 *     reported estimate is unchanged; skip(n) likewise;
 *   - otherwise update returns OK, IMPLAUSIBLE or NOT_READY, and
 *     parameters() agrees with the last status; IMPLAUSIBLE exactly when a
 *     mass of the reported estimate is <= 0 or another parameter < 0 (the
 *     chain models: every parameter is an element declared positive);
 *   - parameters() never reports a non-finite number (extreme but finite
 *     inputs may overflow inside the kernels: the readiness test must refuse
 *     such an estimate), and leaves theta untouched when not ready;
 *   - const entry points (parameters, rcond) do not modify the struct.
 * Meant to run under AddressSanitizer + UndefinedBehaviorSanitizer.
 *
 * Built with -DMSD_LIBFUZZER (clang -fsanitize=fuzzer) the same checks run
 * from LLVMFuzzerTestOneInput, which reads the fuzz bytes as a command
 * stream (see fuzz_bytes below) instead of main().
 */
#include <float.h>
#include <math.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "msd_estimator.h"

#define N_VALUES (MSD_N_DOF + MSD_N_INPUTS)

/* ------------------------------------------------------ number palette */

static int is_float(void)
{
    return sizeof(msd_real) == sizeof(float);
}

/* decimal exponent of the "extreme" magnitudes: 1e+-30 or 1e+-300 */
static double extreme_exp(void)
{
    return is_float() ? 30.0 : 300.0;
}

static double real_max(void)
{
    return is_float() ? (double)FLT_MAX : DBL_MAX;
}

static double real_min(void)        /* smallest normal */
{
    return is_float() ? (double)FLT_MIN : DBL_MIN;
}

/* ------------------------------------------------------------ checking */

typedef struct {
    msd_estimator_t e;
    msd_estimator_t before;            /* copy taken before each call */
    int initialised;                   /* a successful init happened */
    int status;                        /* what parameters() must answer */
    uint64_t seed;
    long call;                         /* calls made, for the failure report */
    long n_update, n_ok, n_not_ready, n_bad, n_init, n_bad_init, n_ok_extreme;
    long n_implausible, n_mismatch, n_dropped;
} fz_state;

static fz_state fz;

static void fz_fail(const char *what)
{
    fprintf(stderr, "fuzz_estimator: FAILED (seed %lu, call %ld): %s\n",
            (unsigned long)fz.seed, fz.call, what);
    abort();
}

static void fz_snapshot(void)
{
    memcpy(&fz.before, &fz.e, sizeof fz.e);
}

static int fz_unchanged(void)
{
    return memcmp(&fz.before, &fz.e, sizeof fz.e) == 0;
}

static int all_finite(const msd_real *v, int n)
{
    int i;
    for (i = 0; i < n; ++i) {
        if (!isfinite(v[i])) {
            return 0;
        }
    }
    return 1;
}

/* parameters() must agree with the last status, report only finite numbers
 * and leave theta alone when not ready; parameters() and rcond() must not
 * touch the struct. */
static void fz_check_report(void)
{
    msd_real theta[MSD_N_PARAMS], pattern[MSD_N_PARAMS];
    int rc, i;
    if (!fz.initialised) {
        return;
    }
    for (i = 0; i < MSD_N_PARAMS; ++i) {
        pattern[i] = (msd_real)(12345.0 + i);
        theta[i] = pattern[i];
    }
    fz_snapshot();
    rc = msd_estimator_parameters(&fz.e, theta);
    if (!fz_unchanged()) {
        fz_fail("parameters() modified the estimator");
    }
    if (rc != fz.status) {
        fz_fail("parameters() returned another status than the last update");
    }
    if (rc == MSD_OK || rc == MSD_IMPLAUSIBLE || rc == MSD_MISMATCH) {
        int physical = 1;
        if (!all_finite(theta, MSD_N_PARAMS)) {
            fz_fail("parameters() returned an estimate that is not finite");
        }
        for (i = 0; i < MSD_N_PARAMS; ++i) {
            /* the bound of each parameter's kind: > 0, >= 0 or none */
            static const int bounds[MSD_N_PARAMS] = MSD_PARAM_BOUNDS;
            if (bounds[i] == 2 ? !(theta[i] > (msd_real)0.0)
                               : bounds[i] == 1 && theta[i] < (msd_real)0.0) {
                physical = 0;
            }
        }
        if (physical != (rc != MSD_IMPLAUSIBLE)) {   /* MISMATCH holds a physical one */
            fz_fail(physical ? "IMPLAUSIBLE for a physical estimate"
                             : "OK or MISMATCH for a non-physical estimate");
        }
    } else if (memcmp(theta, pattern, sizeof theta) != 0) {
        fz_fail("parameters() wrote theta without an estimate");
    }
    if (msd_estimator_parameters(&fz.e, NULL) != MSD_BAD_INPUT
        || msd_estimator_parameters(NULL, theta) != MSD_BAD_INPUT) {
        fz_fail("parameters() accepted a NULL pointer");
    }
    (void)msd_estimator_rcond(&fz.e);
    (void)msd_estimator_residual(&fz.e);
    if (!fz_unchanged()) {
        fz_fail("rcond(), residual() or parameters(NULL) modified the estimator");
    }
    if (msd_estimator_rcond(NULL) != (msd_real)0.0) {
        fz_fail("rcond(NULL) is not 0");
    }
    if (msd_estimator_residual(NULL) != (msd_real)1.0) {
        fz_fail("residual(NULL) is not 1");
    }
}

/* -1: init must refuse, 1: must accept, 0: too close to a boundary to say
 * (the module rounds window / dt in its own precision).  Float modules
 * refuse window 0 (one growing window). */
static int fz_expect_init(msd_real dt, msd_real window)
{
    double ratio, edge, most = (double)MSD_MAX_WINDOW_STEPS;
    if (!isfinite(dt) || !isfinite(window) || !(dt > (msd_real)0.0) || window < (msd_real)0.0) {
        return -1;
    }
    if (!(window > (msd_real)0.0)) {
        return is_float() ? -1 : 1;
    }
    ratio = (double)window / (double)dt;
    if (ratio >= most * (1.0 + 1e-5)) {
        return -1;
    }
    if (ratio >= most * (1.0 - 1e-5)) {
        return 0;
    }
    edge = (double)MSD_N_START + 1.5;  /* round(ratio) < N_START + 2 is refused */
    if (ratio < edge - 1e-3) {
        return -1;
    }
    if (ratio < edge + 1e-3) {
        return 0;
    }
    return 1;
}

static int fz_init(msd_real dt, msd_real window)
{
    int expect = fz_expect_init(dt, window), rc;
    fz.call += 1;
    if (msd_estimator_init(NULL, dt, window) != MSD_BAD_INPUT) {
        fz_fail("init(NULL) did not return BAD_INPUT");
    }
    fz_snapshot();
    rc = msd_estimator_init(&fz.e, dt, window);
    if (rc == MSD_BAD_INPUT) {
        fz.n_bad_init += 1;
        if (expect == 1) {
            fz_fail("init refused a valid dt/window");
        }
        if (!fz_unchanged()) {
            fz_fail("init returned BAD_INPUT and modified the estimator");
        }
    } else if (rc == MSD_OK) {
        fz.n_init += 1;
        if (expect == -1) {
            fz_fail("init accepted a bad dt/window");
        }
        fz.initialised = 1;
        fz.status = MSD_NOT_READY;
    } else {
        fz_fail("init returned a code other than OK and BAD_INPUT");
    }
    fz_check_report();
    return rc;
}

/* a dropped sample (NaN/Inf) or skip(n): the reported estimate and status
 * stay, the dropped count grows by n */
static void fz_check_drop(int rc, int64_t n)
{
    msd_real before[MSD_N_PARAMS], after[MSD_N_PARAMS];
    int st0 = msd_estimator_parameters(&fz.before, before);
    int st1 = msd_estimator_parameters(&fz.e, after);
    fz.n_dropped += 1;
    if (rc != st0 || st1 != st0 || (st0 != MSD_NOT_READY && memcmp(before, after, sizeof after))) {
        fz_fail("a dropped sample changed the reported estimate or status");
    }
    if (msd_estimator_dropped(&fz.e) != msd_estimator_dropped(&fz.before) + n) {
        fz_fail("a dropped sample was not counted");
    }
}

/* null: bit 0 estimator, bit 1 y, bit 2 u passed as NULL */
static int fz_update(const msd_real y[MSD_N_DOF], const msd_real u[MSD_N_INPUTS], int null,
                     int extreme)
{
    int dropped = !all_finite(y, MSD_N_DOF) || !all_finite(u, MSD_N_INPUTS);
    int rc;
    if (!fz.initialised) {
        return MSD_NOT_READY;
    }
    fz.call += 1;
    fz.n_update += 1;
    fz_snapshot();
    rc = msd_estimator_update((null & 1) ? NULL : &fz.e, (null & 2) ? NULL : y,
                              (null & 4) ? NULL : u);
    if (null) {
        fz.n_bad += 1;
        if (rc != MSD_BAD_INPUT) {
            fz_fail("update accepted a NULL pointer");
        }
        if (!fz_unchanged()) {
            fz_fail("update returned BAD_INPUT and modified the estimator");
        }
        fz_check_report();
        return rc;
    }
    if (rc == MSD_OK) {
        fz.n_ok += 1;
        fz.n_ok_extreme += extreme;
    } else if (rc == MSD_NOT_READY) {
        fz.n_not_ready += 1;
    } else if (rc == MSD_IMPLAUSIBLE) {
        fz.n_implausible += 1;
    } else if (rc == MSD_MISMATCH) {
        fz.n_mismatch += 1;
    } else {
        fz_fail(rc == MSD_BAD_INPUT ? "update refused a sample"
                                    : "update returned an unknown status");
    }
    if (dropped) {
        fz_check_drop(rc, 1);
    }
    fz.status = rc;
    fz_check_report();
    return rc;
}

static void fz_skip(int64_t n)
{
    int rc;
    if (!fz.initialised) {
        return;
    }
    fz.call += 1;
    if (msd_estimator_skip(NULL, 1) != MSD_BAD_INPUT) {
        fz_fail("skip(NULL) did not return BAD_INPUT");
    }
    fz_snapshot();
    rc = msd_estimator_skip(&fz.e, n);
    if (n < 0) {
        if (rc != MSD_BAD_INPUT || !fz_unchanged()) {
            fz_fail("skip(n < 0) was not refused, or changed the estimator");
        }
        return;
    }
    fz_check_drop(rc, n);
    fz.status = rc;
    fz_check_report();
}

static void fz_min_rcond(msd_real v)
{
    int good = v > (msd_real)0.0 && v < (msd_real)1.0, rc;   /* false for NaN */
    fz.call += 1;
    if (msd_estimator_set_min_rcond(NULL, v) != MSD_BAD_INPUT) {
        fz_fail("set_min_rcond(NULL) did not return BAD_INPUT");
    }
    if (!fz.initialised) {
        return;
    }
    fz_snapshot();
    rc = msd_estimator_set_min_rcond(&fz.e, v);
    if (good ? rc != MSD_OK : rc != MSD_BAD_INPUT) {
        fz_fail(good ? "set_min_rcond refused a value in (0, 1)"
                     : "set_min_rcond accepted a value outside (0, 1)");
    }
    if (!good && !fz_unchanged()) {
        fz_fail("set_min_rcond returned BAD_INPUT and modified the estimator");
    }
    fz_check_report();
}

static void fz_restart(void)
{
    fz.call += 1;
    msd_estimator_restart(NULL);
    if (fz.initialised) {
        msd_estimator_restart(&fz.e);
        fz_check_report();          /* availability changes at the next update */
    }
}

static void fz_reset(void)
{
    fz.call += 1;
    msd_estimator_reset(NULL);
    if (fz.initialised) {
        msd_estimator_reset(&fz.e);
        fz.status = MSD_NOT_READY;
        fz_check_report();
    }
}

static void fz_hold(int hold)
{
    fz.call += 1;
    msd_estimator_set_hold(NULL, hold);
    if (fz.initialised) {
        msd_estimator_set_hold(&fz.e, hold);
        if (fz.status != MSD_NOT_READY) {   /* another estimate: its own plausibility */
            msd_real theta[MSD_N_PARAMS];
            fz.status = msd_estimator_parameters(&fz.e, theta);
        }
        fz_check_report();
    }
}

#ifndef MSD_LIBFUZZER

/* ---------------------------------------------------------------- PRNG */

typedef struct {
    uint64_t s;
} fz_rng;

static uint64_t fz_next(fz_rng *r)
{
    uint64_t x = r->s;
    x ^= x >> 12;
    x ^= x << 25;
    x ^= x >> 27;
    r->s = x;
    return x * UINT64_C(2685821657736338717);
}

static void fz_seed(fz_rng *r, uint64_t seed)
{
    /* splitmix64 of the seed: never a zero state */
    uint64_t z = seed + UINT64_C(0x9E3779B97F4A7C15);
    z = (z ^ (z >> 30)) * UINT64_C(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)) * UINT64_C(0x94D049BB133111EB);
    z ^= z >> 31;
    r->s = z ? z : UINT64_C(1);
}

static double fz_unit(fz_rng *r)            /* [0, 1) */
{
    return (double)(fz_next(r) >> 11) * (1.0 / 9007199254740992.0);
}

static double fz_uniform(fz_rng *r, double a, double b)
{
    return a + (b - a) * fz_unit(r);
}

static long fz_int(fz_rng *r, long lo, long hi)    /* [lo, hi] */
{
    return lo + (long)(fz_next(r) % (uint64_t)(hi - lo + 1));
}

static int fz_chance(fz_rng *r, double p)
{
    return fz_unit(r) < p;
}

/* ----------------------------------------------- random special numbers */

static msd_real real_denormal(fz_rng *r)
{
    /* min normal / 2^k, k in 1..20: subnormal in either precision */
    return (msd_real)(real_min() * ldexp(1.0, -(int)fz_int(r, 1, 20)));
}

static msd_real real_nonfinite(fz_rng *r)
{
    volatile double zero = 0.0;
    switch (fz_int(r, 0, 2)) {
    case 0:
        return (msd_real)NAN;
    case 1:
        return (msd_real)(1.0 / zero);
    default:
        return (msd_real)(-1.0 / zero);
    }
}

/* a finite value from the whole range, weighted towards trouble */
static msd_real real_wild(fz_rng *r)
{
    double e = extreme_exp();
    double sign = fz_chance(r, 0.5) ? -1.0 : 1.0;
    switch (fz_int(r, 0, 9)) {
    case 0:
        return (msd_real)0.0;
    case 1:
        return (msd_real)(sign * 0.0);
    case 2:
        return (msd_real)sign * real_denormal(r);
    case 3:
        return (msd_real)(sign * real_min());
    case 4:
        return (msd_real)(sign * real_max() * fz_uniform(r, 0.5, 1.0));
    case 5:
        return (msd_real)(sign * pow(10.0, e));
    case 6:
        return (msd_real)(sign * pow(10.0, -e));
    case 7:
        return (msd_real)(sign * pow(10.0, fz_uniform(r, -e, e)));
    default:
        return (msd_real)fz_uniform(r, -1.0, 1.0);
    }
}

/* ------------------------------------------------------ signal sources */

enum { SIG_PLANT, SIG_NOISE, SIG_WILD, SIG_CONST, SIG_STEP, SIG_COUNT };

typedef struct {
    int kind;
    double sy, su;                          /* scales of positions and forces */
    double x[MSD_N_DOF], v[MSD_N_DOF];      /* plant state */
    double freq[MSD_N_INPUTS][3], phase[MSD_N_INPUTS][3];
    double level[N_VALUES];                 /* constants and step heights */
    long k, step_at;
} fz_signal;

static double fz_scale(fz_rng *r)
{
    double e = extreme_exp();
    switch (fz_int(r, 0, 5)) {
    case 0:
        return pow(10.0, e);
    case 1:
        return pow(10.0, -e);
    case 2:
        return pow(10.0, fz_uniform(r, -e, e));
    case 3:
        return real_min() * 0.25;          /* everything subnormal */
    default:
        return 1.0;
    }
}

static void fz_signal_start(fz_rng *r, fz_signal *s)
{
    int i, j;
    memset(s, 0, sizeof *s);
    s->kind = (int)fz_int(r, 0, SIG_COUNT - 1);
    if (s->kind == SIG_PLANT && fz_chance(r, 0.3)) {
        s->sy = 1.0;                        /* realistic: mostly well posed */
        s->su = 1.0;
    } else if (s->kind == SIG_PLANT && fz_chance(r, 0.3)) {
        /* well-conditioned normal equations whose solution overflows:
         * theta scales as su / sy = 10^(1.1 E .. 1.3 E), beyond the range;
         * su stays below 10^E, finite */
        double e = extreme_exp(), ey = fz_uniform(r, -0.45 * e, -0.3 * e);
        s->sy = pow(10.0, ey);
        s->su = pow(10.0, ey + fz_uniform(r, 1.1 * e, 1.3 * e));
    } else {
        s->sy = fz_scale(r);
        s->su = fz_chance(r, 0.5) ? s->sy : fz_scale(r);
    }
    for (i = 0; i < MSD_N_DOF; ++i) {
        s->x[i] = fz_uniform(r, -1e-2, 1e-2);
        s->v[i] = fz_uniform(r, -1e-1, 1e-1);
    }
    for (i = 0; i < MSD_N_INPUTS; ++i) {
        for (j = 0; j < 3; ++j) {
            s->freq[i][j] = fz_uniform(r, 0.5, 8.0);
            s->phase[i][j] = fz_uniform(r, 0.0, 6.283185307179586);
        }
    }
    for (i = 0; i < N_VALUES; ++i) {
        s->level[i] = fz_chance(r, 0.2) ? 0.0 : fz_uniform(r, -1.0, 1.0);
    }
    s->step_at = fz_int(r, 0, 400);
}

/* chain of unit masses, c = 0.4, k = 60..110, forced by three sines per
 * input; semi-implicit Euler with a fixed step (the estimator's dt only
 * rescales time, hence the parameters) */
static void fz_plant(fz_signal *s, double f[MSD_N_INPUTS])
{
    const double hp = 2e-3;
    double a[MSD_N_DOF], load[MSD_N_DOF];
    double t = (double)s->k * hp;
    int i, j;
    for (i = 0; i < MSD_N_DOF; ++i) {
        load[i] = 0.0;
    }
    for (i = 0; i < MSD_N_INPUTS; ++i) {
        f[i] = 0.0;
        for (j = 0; j < 3; ++j) {
            f[i] += sin(s->freq[i][j] * t + s->phase[i][j]);
        }
        load[i % MSD_N_DOF] += f[i];
    }
    for (i = 0; i < MSD_N_DOF; ++i) {
        double k1 = 60.0 + 10.0 * i, k2 = 70.0 + 10.0 * i;
        double left = i > 0 ? s->x[i - 1] : 0.0, right = i + 1 < MSD_N_DOF ? s->x[i + 1] : 0.0;
        a[i] = load[i] - 0.4 * s->v[i] - k1 * (s->x[i] - left) - k2 * (s->x[i] - right);
    }
    for (i = 0; i < MSD_N_DOF; ++i) {
        s->v[i] += hp * a[i];
        s->x[i] += hp * s->v[i];
    }
}

static void fz_signal_next(fz_rng *r, fz_signal *s, msd_real y[MSD_N_DOF], msd_real u[MSD_N_INPUTS])
{
    double f[MSD_N_INPUTS];
    int i;
    switch (s->kind) {
    case SIG_PLANT:
        fz_plant(s, f);
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = (msd_real)(s->sy * s->x[i]);
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = (msd_real)(s->su * f[i]);
        }
        break;
    case SIG_NOISE:
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = (msd_real)(s->sy * fz_uniform(r, -1.0, 1.0));
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = (msd_real)(s->su * fz_uniform(r, -1.0, 1.0));
        }
        break;
    case SIG_WILD:
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = real_wild(r);
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = real_wild(r);
        }
        break;
    case SIG_CONST:
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = (msd_real)(s->sy * s->level[i]);
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = (msd_real)(s->su * s->level[MSD_N_DOF + i]);
        }
        break;
    default: {                              /* a huge step, then a jump back */
        double g = s->k < s->step_at ? 0.0 : (s->k < 2 * s->step_at + 50 ? 1.0 : -1.0);
        double big = pow(10.0, extreme_exp());
        for (i = 0; i < MSD_N_DOF; ++i) {
            y[i] = (msd_real)(g * big * s->level[i]);
        }
        for (i = 0; i < MSD_N_INPUTS; ++i) {
            u[i] = (msd_real)(g * big * s->level[MSD_N_DOF + i]);
        }
        break;
    }
    }
    s->k += 1;
}

/* ------------------------------------------------------- configuration */

static void fz_bad_configs(fz_rng *r)
{
    volatile double zero = 0.0;
    const double inf = 1.0 / zero;
    const double bad[][2] = {
        {0.0, 0.0}, {-1e-3, 0.0}, {-0.0, 0.0}, {1e-3, -1.0}, {1e-3, -1e-3},
        {0.0, 0.1}, {-1e-3, 0.1}, {1e-3, inf}, {inf, 0.1}, {-inf, 0.1}, {1e-3, -inf},
        {1e-3, (double)(MSD_N_START + 1) * 1e-3},       /* one sample too short */
        {1e-3, 1e-3}, {1e-3, 1e-9},                      /* far too short */
        {1e-30, 1.0}, {1e-3, 1e7},                       /* window / dt too large */
    };
    size_t i;
    int k;
    for (i = 0; i < sizeof bad / sizeof bad[0]; ++i) {
        if (fz_chance(r, 0.5)) {
            fz_init((msd_real)bad[i][0], (msd_real)bad[i][1]);
        }
    }
    for (k = 0; k < 3; ++k) {
        msd_real nf = real_nonfinite(r), dt;
        fz_init(nf, (msd_real)0.1);
        fz_init((msd_real)1e-3, nf);
        dt = real_wild(r);          /* sequenced: the order of argument */
        fz_init(dt, real_wild(r));  /* evaluation is unspecified */
    }
}

static void fz_good_config(fz_rng *r)
{
    double dt = pow(10.0, fz_uniform(r, -6.0, -1.0)), window = 0.0;
    long steps;
    if (fz_chance(r, 0.1)) {
        dt = pow(10.0, fz_uniform(r, -extreme_exp(), extreme_exp()));
    }
    if (fz_chance(r, 0.7)) {
        /* long windows now and then: a float module is ready only once rcond
         * passes its floor (~0.05), typically after a thousand samples */
        steps = fz_chance(r, 0.2)    ? fz_int(r, MSD_N_START + 2, MSD_N_START + 6)
                : fz_chance(r, 0.2) ? fz_int(r, 1000, 6000)
                                     : fz_int(r, MSD_N_START + 2, 600);
        window = (double)steps * dt;
    }
    if (fz_init((msd_real)dt, (msd_real)window) != MSD_OK && !fz.initialised) {
        fz_init((msd_real)1e-3, (msd_real)(is_float() ? 0.1 : 0.0));
    }
    if (fz_chance(r, 0.3)) {
        fz_min_rcond((msd_real)pow(10.0, fz_uniform(r, -12.0, -0.01)));
    }
    if (fz_chance(r, 0.3)) {
        fz_hold((int)fz_int(r, 0, 1));
    }
}

static msd_real fz_any_rcond(fz_rng *r)
{
    switch (fz_int(r, 0, 6)) {
    case 0:
        return (msd_real)0.0;
    case 1:
        return (msd_real)-1e-6;
    case 2:
        return (msd_real)1.0;
    case 3:
        return (msd_real)2.0;
    case 4:
        return real_nonfinite(r);
    case 5:
        return real_denormal(r);
    default:
        return (msd_real)pow(10.0, fz_uniform(r, -10.0, -0.1));
    }
}

static void fz_round(fz_rng *r)
{
    fz_signal sig;
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS];
    long n, k;
    int extreme;
    fz_bad_configs(r);
    fz_good_config(r);
    fz_signal_start(r, &sig);
    extreme = sig.sy != 1.0 || sig.su != 1.0 || sig.kind == SIG_WILD || sig.kind == SIG_STEP;
    n = fz_chance(r, 0.15) ? fz_int(r, 2500, 8000) : fz_int(r, 20, 2500);
    for (k = 0; k < n; ++k) {
        int null = 0;
        fz_signal_next(r, &sig, y, u);
        if (fz_chance(r, 0.02)) {                       /* non-finite somewhere */
            int where = (int)fz_int(r, 0, N_VALUES - 1), count = (int)fz_int(r, 1, 3);
            for (; count > 0; --count, where = (int)fz_int(r, 0, N_VALUES - 1)) {
                if (where < MSD_N_DOF) {
                    y[where] = real_nonfinite(r);
                } else {
                    u[where - MSD_N_DOF] = real_nonfinite(r);
                }
            }
        }
        if (fz_chance(r, 0.005)) {
            null = (int)fz_int(r, 1, 7);
        }
        fz_update(y, u, null, extreme);
        if (fz_chance(r, 0.003)) {
            fz_restart();
        }
        if (fz_chance(r, 0.002)) {
            fz_skip(fz_chance(r, 0.1) ? -fz_int(r, 1, 3) : fz_int(r, 0, 50));
        }
        if (fz_chance(r, 0.0007)) {
            fz_reset();
        }
        if (fz_chance(r, 0.002)) {
            fz_min_rcond(fz_any_rcond(r));
        }
        if (fz_chance(r, 0.001)) {
            fz_hold((int)fz_int(r, -2, 2));
        }
        if (fz_chance(r, 0.0005)) {
            if (fz_chance(r, 0.5)) {
                fz_bad_configs(r);
            } else {
                fz_good_config(r);
            }
        }
    }
}

int main(int argc, char **argv)
{
    fz_rng r;
    long rounds = 300, i;
    fz.seed = argc > 1 ? (uint64_t)strtoull(argv[1], NULL, 0) : 1u;
    if (argc > 2) {
        rounds = atol(argv[2]);
    }
    if (rounds < 1) {
        fprintf(stderr, "usage: fuzz_estimator [SEED [ROUNDS]]\n");
        return 2;
    }
    fz_seed(&r, fz.seed);
    for (i = 0; i < rounds; ++i) {
        fz_round(&r);
    }
    printf("fuzz seed %lu rounds %ld updates %ld ok %ld ok_extreme %ld not_ready %ld "
           "bad_input %ld inits %ld refused_inits %ld implausible %ld mismatch %ld "
           "dropped %ld: all checks passed\n",
           (unsigned long)fz.seed, rounds, fz.n_update, fz.n_ok, fz.n_ok_extreme,
           fz.n_not_ready, fz.n_bad, fz.n_init, fz.n_bad_init, fz.n_implausible, fz.n_mismatch,
           fz.n_dropped);
    /* the harness itself: every outcome must have been exercised */
    /* (a float module is ready only on rich excitation: in the fuzz's signals
     * its estimates may all be flagged IMPLAUSIBLE) */
    if (fz.n_ok + fz.n_implausible == 0 || fz.n_not_ready == 0 || fz.n_bad == 0
        || fz.n_bad_init == 0 || fz.n_dropped == 0) {
        fprintf(stderr, "fuzz_estimator: some outcome was never exercised; more rounds?\n");
        return 1;
    }
    return 0;
}

#else /* MSD_LIBFUZZER */

/* ------------------------------------------------- libFuzzer entry point
 *
 * Byte stream: the first byte picks the window (0: none, else
 * N_START + 1 + byte samples, so byte 0x01 is one sample too short and
 * refused), dt is 1e-3.  Then commands, one byte each, with operands:
 *   0-4  update: one value code per y and u entry (see fz_value), the
 *        command's upper bits select NULL pointers now and then
 *   5    restart     6 reset     7 set_hold(next byte & 1), or with bit 1 of
 *        the next byte skip((next byte >> 2) - 8)
 *   8    set_min_rcond(value)    9 init(value, value)
 * A value code below 0xF0 is a small number (code - 120) / 8; 0xF0-0xFE a
 * special (zero, -0, denormal, min, max, 1e+-E, NaN, +-Inf); 0xFF takes the
 * next sizeof(msd_real) bytes as a raw bit pattern. */

typedef struct {
    const uint8_t *p, *end;
} fz_bytes;

static int fz_byte(fz_bytes *b, uint8_t *out)
{
    if (b->p >= b->end) {
        return 0;
    }
    *out = *b->p++;
    return 1;
}

static msd_real fz_value(fz_bytes *b)
{
    volatile double zero = 0.0;
    uint8_t c = 0;
    msd_real v;
    double e = extreme_exp();
    if (!fz_byte(b, &c) || c < 0xF0) {
        return (msd_real)(((double)c - 120.0) / 8.0);
    }
    switch (c) {
    case 0xF0:
        return (msd_real)0.0;
    case 0xF1:
        return (msd_real)-0.0;
    case 0xF2:
        return (msd_real)(real_min() * 0.125);
    case 0xF3:
        return (msd_real)real_min();
    case 0xF4:
        return (msd_real)real_max();
    case 0xF5:
        return (msd_real)-real_max();
    case 0xF6:
        return (msd_real)pow(10.0, e);
    case 0xF7:
        return (msd_real)pow(10.0, -e);
    case 0xF8:
        return (msd_real)-pow(10.0, e);
    case 0xF9:
        return (msd_real)NAN;
    case 0xFA:
        return (msd_real)(1.0 / zero);
    case 0xFB:
        return (msd_real)(-1.0 / zero);
    case 0xFF:
        if (b->end - b->p >= (ptrdiff_t)sizeof v) {
            memcpy(&v, b->p, sizeof v);
            b->p += sizeof v;
            return v;
        }
        return (msd_real)1.0;
    default:
        return (msd_real)(0.5 * (double)(c - 0xF0));
    }
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    fz_bytes b;
    uint8_t c = 0;
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS];
    int i;
    b.p = data;
    b.end = data + size;
    memset(&fz, 0, sizeof fz);
    if (!fz_byte(&b, &c)) {
        return 0;
    }
    fz_init((msd_real)1e-3, c == 0 && !is_float()
                                ? (msd_real)0.0
                                : (msd_real)(1e-3 * (double)(MSD_N_START + 1 + c)));
    if (!fz.initialised) {
        return 0;
    }
    while (fz_byte(&b, &c)) {
        switch (c % 10) {
        case 0: case 1: case 2: case 3: case 4:
            for (i = 0; i < MSD_N_DOF; ++i) {
                y[i] = fz_value(&b);
            }
            for (i = 0; i < MSD_N_INPUTS; ++i) {
                u[i] = fz_value(&b);
            }
            fz_update(y, u, c >= 240 ? (c - 240) % 8 : 0, 0);
            break;
        case 5:
            fz_restart();
            break;
        case 6:
            fz_reset();
            break;
        case 7:
            fz_byte(&b, &c);
            if (c & 2) {
                fz_skip((int64_t)(c >> 2) - 8);
            } else {
                fz_hold(c & 1);
            }
            break;
        case 8:
            fz_min_rcond(fz_value(&b));
            break;
        default: {
            msd_real dt = fz_value(&b);
            fz_init(dt, fz_value(&b));
            break;
        }
        }
    }
    return 0;
}

#endif /* MSD_LIBFUZZER */
