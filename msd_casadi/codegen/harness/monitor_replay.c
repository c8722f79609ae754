/* Replays window estimates through the generated change detector.
 *
 *   monitor_replay WINDOWS
 *
 * WINDOWS: float64 records [t_start, t_end, usable, theta_0 .. theta_(p-1)].
 * Prints one line per window: the status and the statistic T^2 (hex, -1 when
 * not tested); after an event also "event t_detect t_change" (hex), the
 * changed mask and the sizes (hex).  Exit 0, or 2 on a bad file.
 */
#include <stdio.h>
#include <stdlib.h>

#include "msd_monitor.h"

#define P MSD_MON_N_PARAMS

int main(int argc, char **argv)
{
    static msd_monitor_t mon;
    double rec[3 + P];
    msd_real theta[P], size[P];
    uint8_t changed[P];
    double t_detect, t_change;
    FILE *f;
    int i, status;
    if (argc != 2 || (f = fopen(argv[1], "rb")) == 0) {
        fprintf(stderr, "usage: monitor_replay WINDOWS\n");
        return 2;
    }
    msd_monitor_init(&mon);
    if (msd_monitor_step(0, 0.0, 0.0, theta, 1) != MSD_MON_BAD_INPUT
        || msd_monitor_event(0, 0, 0, 0, 0) != MSD_MON_BAD_INPUT
        || msd_monitor_event(&mon, &t_detect, 0, 0, 0) != 0) {
        fprintf(stderr, "NULL pointers or the empty event not refused\n");
        return 2;
    }
    while (fread(rec, sizeof rec[0], 3 + P, f) == 3 + P) {
        for (i = 0; i < P; ++i) {
            theta[i] = (msd_real)rec[3 + i];
        }
        status = msd_monitor_step(&mon, rec[0], rec[1], theta, rec[2] != 0.0);
        printf("%d %a", status, (double)mon.statistic2);
        if (status == MSD_MON_EVENT) {
            msd_monitor_event(&mon, &t_detect, &t_change, changed, size);
            printf(" event %a %a ", t_detect, t_change);
            for (i = 0; i < P; ++i) {
                printf("%d", changed[i]);
            }
            for (i = 0; i < P; ++i) {
                printf(" %a", (double)size[i]);
            }
        }
        printf("\n");
    }
    fclose(f);
    return 0;
}
