/* One vision period of an FMI 2.0 co-simulation FMU in one call: its real inputs set, n communication
 * steps with the outputs read after each, then one integer output read. It is the loop of
 * microservo.fmus.stage.StageFMU.step_samples, calling the FMU's own fmi2SetReal, fmi2DoStep,
 * fmi2GetReal, fmi2GetBoolean and fmi2GetInteger (their addresses from the library fmpy loaded) in the
 * same order with the same arguments. The only arithmetic is the time grid, t_{i+1} = t_i + h in
 * double, which is the Python loop's addition.
 *
 * The arguments are one struct sample_args (below; microservo.native.fmi2_samples mirrors it as a
 * ctypes.Structure): the FMU's five functions and its component, the step count n, the counts of real and
 * boolean outputs and of real inputs, the time grid (t0, h), the value references, and the buffers: real
 * (n rows of n_real), sat (n rows of n_bool fmi2Booleans), times (the n ends of the steps), fail, in (n_in
 * reals) and int_out (one fmi2Integer).
 * Returns 0, or 1 when a call returned more than fmi2Warning: fail[] = { call (0 doStep, 1 getReal,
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

struct sample_args {
    void *do_step, *get_real, *get_bool, *set_real, *get_int, *component;
    int64_t n, n_real, n_bool, n_in;
    double t0, h;
    void *vr_real, *vr_bool, *real, *sat, *times, *fail, *vr_in, *in, *vr_int, *int_out;
};

int fmi2_samples_args(const struct sample_args *a)
{
    const DoStep do_step = (DoStep)a->do_step;
    const GetReal get_real = (GetReal)a->get_real;
    const GetInt get_bool = (GetInt)a->get_bool;
    const SetReal set_real = (SetReal)a->set_real;
    const GetInt get_int = (GetInt)a->get_int;
    void *const comp = a->component;
    const int64_t n = a->n;
    const size_t n_real = (size_t)a->n_real, n_bool = (size_t)a->n_bool, n_in = (size_t)a->n_in;
    const unsigned int *vr_real = a->vr_real, *vr_bool = a->vr_bool, *vr_in = a->vr_in, *vr_int = a->vr_int;
    double *real = a->real, *times = a->times;
    int *sat = a->sat;
    int64_t *fail = a->fail;
    const double h = a->h;
    double t = a->t0;
    int status = set_real(comp, vr_in, n_in, (const double *)a->in);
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
    status = get_int(comp, vr_int, 1, (int *)a->int_out);
    if (status > 1) return failed(fail, 4, status, n - 1);
    return 0;
}
