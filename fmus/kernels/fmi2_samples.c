/* One vision period of an FMI 2.0 co-simulation FMU in one call: its real inputs set, n communication
 * steps with the outputs read after each, then one integer output read. It is the loop of
 * microservo.fmus.stage.StageFMU.step_samples, calling the FMU's own fmi2SetReal, fmi2DoStep,
 * fmi2GetReal, fmi2GetBoolean and fmi2GetInteger (their addresses from the library fmpy loaded) in the
 * same order with the same arguments. The only arithmetic is the time grid, t_{i+1} = t_i + h in
 * double, which is the Python loop's addition.
 *
 * fns = { fmi2DoStep, fmi2GetReal, fmi2GetBoolean, fmi2SetReal, fmi2GetInteger, component }
 * ip  = { n, n_real, n_bool, n_in }         dp = { t0, h }
 * p   = { vr_real, vr_bool, real (n rows of n_real), sat (n rows of n_bool fmi2Booleans), times (the n
 *         ends of the steps), fail, vr_in, in (n_in reals), vr_int, int_out (one fmi2Integer) }
 * Returns 0, or 1 when a call returned more than fmi2Warning: fail = { call (0 doStep, 1 getReal,
 * 2 getBoolean, 3 setReal, 4 getInteger), status, step index }; the steps before it are done (their
 * rows written), and a failed get follows its step.
 */
#include <stddef.h>
#include <stdint.h>

typedef int (*DoStep)(void *, double, double, int);
typedef int (*GetReal)(void *, const unsigned int *, size_t, double *);
typedef int (*SetReal)(void *, const unsigned int *, size_t, const double *);
typedef int (*GetInt)(void *, const unsigned int *, size_t, int *); /* fmi2Boolean and fmi2Integer: int */

static int failed(int64_t *fail, int call, int status, int64_t i)
{
    fail[0] = call;
    fail[1] = status;
    fail[2] = i;
    return 1;
}

int fmi2_samples(void *const *fns, const int64_t *ip, const double *dp, void *const *p)
{
    const DoStep do_step = (DoStep)fns[0];
    const GetReal get_real = (GetReal)fns[1];
    const GetInt get_bool = (GetInt)fns[2];
    const SetReal set_real = (SetReal)fns[3];
    const GetInt get_int = (GetInt)fns[4];
    void *const comp = fns[5];
    const int64_t n = ip[0];
    const size_t n_real = (size_t)ip[1], n_bool = (size_t)ip[2], n_in = (size_t)ip[3];
    const unsigned int *vr_real = p[0], *vr_bool = p[1], *vr_in = p[6], *vr_int = p[8];
    double *real = p[2], *times = p[4];
    int *sat = p[3];
    int64_t *fail = p[5];
    const double h = dp[1];
    double t = dp[0];
    int status = set_real(comp, vr_in, n_in, (const double *)p[7]);
    if (status > 1) return failed(fail, 3, status, 0);
    for (int64_t i = 0; i < n; i++) {
        status = do_step(comp, t, h, 1);
        if (status > 1) return failed(fail, 0, status, i);
        t += h;
        times[i] = t;
        status = get_real(comp, vr_real, n_real, real + i * (int64_t)n_real);
        if (status > 1) return failed(fail, 1, status, i);
        status = get_bool(comp, vr_bool, n_bool, sat + i * (int64_t)n_bool);
        if (status > 1) return failed(fail, 2, status, i);
    }
    status = get_int(comp, vr_int, 1, (int *)p[9]);
    if (status > 1) return failed(fail, 4, status, n - 1);
    return 0;
}
