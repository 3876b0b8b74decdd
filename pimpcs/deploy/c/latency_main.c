#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "controller.h"

static volatile double sink;

int main(int argc, char **argv)
{
    const long n = argc > 1 ? strtol(argv[1], NULL, 10) : 100000;
    double s[${P}_NX], u[${P}_NU], acc = 0.0;
    struct timespec t0, t1;
    long k;
    int i;
    for (i = 0; i < ${P}_NU; ++i) {
        u[i] = 0.0;
    }
    for (k = 0; k < 1000 + n; ++k) {
        if (k == 1000) {
            clock_gettime(CLOCK_MONOTONIC, &t0);
        }
        /* the next state depends on the last output and on k: calls can neither be hoisted
           nor overlapped, as in a closed loop */
        for (i = 0; i < ${P}_NX; ++i) {
            s[i] = 0.3 * (i + 1) - 1.0 + 1e-3 * u[i % ${P}_NU] + 1e-6 * (double)(k & 1023);
        }
        ${name}(s, u);
        acc += u[0];
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    sink = acc;
    printf("%.6f\n", ((double)(t1.tv_sec - t0.tv_sec) * 1e9
                       + (double)(t1.tv_nsec - t0.tv_nsec)) / (double)n);
    return 0;
}
