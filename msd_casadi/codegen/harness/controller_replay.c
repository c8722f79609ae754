/* Replay of controller vectors exported from Python
 * (msd_casadi.codegen.write_controller_vectors): the same
 * positions, reference segments, gains and parameter switch through
 * msd_controller_update(); compares the forces.  At one sample a NaN
 * position is fed first: it must return MSD_BAD_INPUT and change nothing.
 *
 *   controller_replay VECTORS [TOLERANCE]
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "msd_controller.h"

static int rd(FILE *f, double *v)
{
    char tok[64];
    if (fscanf(f, "%63s", tok) != 1) {
        return 0;
    }
    *v = strtod(tok, NULL);
    return 1;
}

int main(int argc, char **argv)
{
    static msd_controller_t ctl, before;
    FILE *f;
    long n_samples, k, k_switch, k_nan;
    int n, m, p, order, n_seg, i, ch;
    double v, worst = 0.0, tol = argc > 2 ? strtod(argv[2], NULL) : 1e-12, dt, t;
    msd_real gains[MSD_CTRL_N_GAINS], th0[MSD_N_PARAMS], th1[MSD_N_PARAMS], start[MSD_N_DOF];
    msd_real y[MSD_N_DOF], u[MSD_N_INPUTS], bad[MSD_N_DOF];
    double ref[MSD_N_INPUTS], seg[3];

    if (argc < 2 || (f = fopen(argv[1], "r")) == NULL) {
        fprintf(stderr, "usage: controller_replay VECTORS [TOLERANCE]\n");
        return 2;
    }
    if (fscanf(f, "msd-ctrl-vectors 1 %ld %d %d %d %d %d %ld", &n_samples, &n, &m, &p, &order,
               &n_seg, &k_switch) != 7 || n != MSD_N_DOF || m != MSD_N_INPUTS
        || p != MSD_N_PARAMS || order != MSD_CTRL_ORDER || !rd(f, &dt)) {
        fprintf(stderr, "controller_replay: %s does not match this module\n", argv[1]);
        return 2;
    }
    for (i = 0; i < MSD_CTRL_N_GAINS && rd(f, &v); ++i) gains[i] = (msd_real)v;
    for (i = 0; i < p && rd(f, &v); ++i) th0[i] = (msd_real)v;
    for (i = 0; i < p && rd(f, &v); ++i) th1[i] = (msd_real)v;
    for (i = 0; i < n && rd(f, &v); ++i) start[i] = (msd_real)v;
    if (msd_controller_init(&ctl, (msd_real)dt, gains, th0) != MSD_OK
        || msd_controller_set_start(&ctl, start) != MSD_OK) {
        fprintf(stderr, "controller_replay: init refused\n");
        return 1;
    }
    for (i = 0; i < n_seg; ++i) {
        if (fscanf(f, "%d", &ch) != 1 || !rd(f, &seg[0]) || !rd(f, &seg[1]) || !rd(f, &seg[2])
            || msd_controller_add_segment(&ctl, ch, (msd_real)seg[0], (msd_real)seg[1],
                                          (msd_real)seg[2]) != MSD_OK) {
            fprintf(stderr, "controller_replay: segment %d refused\n", i);
            return 1;
        }
    }
    k_nan = n_samples / 2;
    for (k = 0; k < n_samples; ++k) {
        if (!rd(f, &t)) {
            return 2;
        }
        for (i = 0; i < n && rd(f, &v); ++i) y[i] = (msd_real)v;
        for (i = 0; i < m && rd(f, &ref[i]); ++i) {
        }
        if (k == k_switch && msd_controller_set_parameters(&ctl, th1) != MSD_OK) {
            return 1;
        }
        if (k == k_nan) {
            memcpy(&before, &ctl, sizeof ctl);
            memcpy(bad, y, sizeof bad);
            bad[n - 1] = (msd_real)NAN;
            if (msd_controller_update(&ctl, (msd_real)t, bad, u) != MSD_BAD_INPUT
                || memcmp(&before, &ctl, sizeof ctl) != 0) {
                printf("NaN position not rejected cleanly at sample %ld\n", k);
                return 1;
            }
        }
        if (msd_controller_update(&ctl, (msd_real)t, y, u) != MSD_OK) {
            printf("update refused at sample %ld\n", k);
            return 1;
        }
        for (i = 0; i < m; ++i) {
            double d = fabs((double)u[i] - ref[i]) / (fabs(ref[i]) + 1.0);
            if (!(d <= worst)) {
                worst = d;
            }
        }
    }
    fclose(f);
    printf("samples %ld max_rel_err %.3e\n", n_samples, worst);
    return worst <= tol ? 0 : 1;
}
