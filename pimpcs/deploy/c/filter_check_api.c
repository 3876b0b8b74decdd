

/* ---- The C API of filter_check.h, around the generated function above -------------------- */

#include "filter_check.h"

/* work sizes the generated function declares (${check}_work) */
#define CHECK_SZ_ARG ${sz_arg}
#define CHECK_SZ_RES ${sz_res}
#define CHECK_SZ_IW ${sz_iw}
#define CHECK_SZ_W ${sz_w}

int ${tests}(const double *y, double *u_c)
{
    const casadi_real *arg[CHECK_SZ_ARG];
    casadi_real *res[CHECK_SZ_RES];
    casadi_int iw[CHECK_SZ_IW];
    casadi_real w[CHECK_SZ_W];
    casadi_real out[${M}_FILTER_NU + 3]; /* u_c, input_ok, decrease_ok, state_ok */
    int i, bits = 0;

    for (i = 0; i < CHECK_SZ_ARG; ++i) {
        arg[i] = 0;
    }
    for (i = 0; i < CHECK_SZ_RES; ++i) {
        res[i] = 0;
    }
    arg[0] = y;
    res[0] = out;
    if (${check}(arg, res, iw, w, 0) != 0) {
        return -1;
    }
    for (i = 0; i < ${M}_FILTER_NU; ++i) {
        u_c[i] = out[i];
    }
    /* a flag is 1.0 or 0.0; a NaN (a NaN state) counts as failed */
    if (out[${M}_FILTER_NU] > 0.5) {
        bits |= ${M}_FILTER_INPUT_OK;
    }
    if (out[${M}_FILTER_NU + 1] > 0.5) {
        bits |= ${M}_FILTER_DECREASE_OK;
    }
    if (out[${M}_FILTER_NU + 2] > 0.5) {
        bits |= ${M}_FILTER_STATE_OK;
    }
    return bits;
}

int ${filtered}(const double *y, double *u_c)
{
    return ${tests}(y, u_c) == ${M}_FILTER_ALL_OK;
}
