/* Firmware test: the host's replay test, on the emulated Cortex-M4F.
 * MSD_VECTORS is the host path of the vector file (semihosting opens it). */
#include <stdio.h>

int replay_run(const char *path, double tol);

#ifndef MSD_VECTORS
#error "define MSD_VECTORS, the vector file's path on the host"
#endif
#ifndef MSD_TOLERANCE
#define MSD_TOLERANCE 1e-12
#endif

int main(void)
{
    int rc = replay_run(MSD_VECTORS, MSD_TOLERANCE);
    printf("firmware replay exit %d\n", rc);
    return rc;
}
