/* n communication steps of an FMI 2.0 co-simulation FMU with its outputs read after each, in one call:
 * the loop of microservo.fmus.stage.StageFMU.step_samples, calling the FMU's own fmi2DoStep,
 * fmi2GetReal and fmi2GetBoolean (their addresses from the library fmpy loaded) in the same order with
 * the same arguments. The only arithmetic is the time grid, t_{i+1} = t_i + h in double, which is the
 * Python loop's addition.
 *
 * fns  = { fmi2DoStep, fmi2GetReal, fmi2GetBoolean, component }
 * ip   = { n, n_real, n_bool }
 * dp   = { t0, h }
 * real = n rows of n_real outputs, sat = n rows of n_bool fmi2Booleans, times = the n ends of the steps.
 * Returns 0, or 1 when a call returned more than fmi2Warning: fail = { call (0 doStep, 1 getReal,
 * 2 getBoolean), status, step index }; the steps before it are done (their rows are written).
 */
#include <stddef.h>
#include <stdint.h>

typedef int (*DoStep)(void *, double, double, int);
typedef int (*GetReal)(void *, const unsigned int *, size_t, double *);
typedef int (*GetBoolean)(void *, const unsigned int *, size_t, int *);

int fmi2_samples(void *const *fns, const int64_t *ip, const double *dp, const unsigned int *vr_real,
                 const unsigned int *vr_bool, double *real, int *sat, double *times, int64_t *fail)
{
    const DoStep do_step = (DoStep)fns[0];
    const GetReal get_real = (GetReal)fns[1];
    const GetBoolean get_bool = (GetBoolean)fns[2];
    void *const comp = fns[3];
    const int64_t n = ip[0];
    const size_t n_real = (size_t)ip[1], n_bool = (size_t)ip[2];
    const double h = dp[1];
    double t = dp[0];
    for (int64_t i = 0; i < n; i++) {
        int call = 0, status = do_step(comp, t, h, 1);
        if (status <= 1) {
            t += h;
            times[i] = t;
            call = 1;
            status = get_real(comp, vr_real, n_real, real + i * (int64_t)n_real);
        }
        if (status <= 1) {
            call = 2;
            status = get_bool(comp, vr_bool, n_bool, sat + i * (int64_t)n_bool);
        }
        if (status > 1) {
            fail[0] = call;
            fail[1] = status;
            fail[2] = i;
            return 1;
        }
    }
    return 0;
}
