/* StageFMU.step_samples' loop in one call: n communication steps of h seconds through the FMU's own
 * fmi2DoStep, each followed by one fmi2GetReal of the outputs and one fmi2GetBoolean of the saturation
 * flags, as microservo.fmus.stage.StageFMU.step_samples makes them from Python (the same calls in the
 * same order with the same arguments; the time advanced as t = t + h in double, as Python does).
 *
 * The FMI 2.0 functions are passed as pointers (those fmpy loaded from the FMU's library), so this
 * file needs no FMI header: the types below are FMI 2.0's (fmi2Component void *, fmi2Real double,
 * fmi2Boolean int, fmi2ValueReference unsigned int, fmi2Status an int enum).
 *
 * Returns the number of steps done: n, or i < n when the i-th fmi2DoStep returned an error status
 * (> fmi2Warning, written to *status; its outputs were not read). times[i] is the time after step i.
 */
#include <stddef.h>

typedef int (*do_step_fn)(void *, double, double, int);
typedef int (*get_real_fn)(void *, const unsigned int *, size_t, double *);
typedef int (*get_bool_fn)(void *, const unsigned int *, size_t, int *);

int step_samples(void *do_step, void *get_real, void *get_bool, void *comp, double t, double h, int n,
                 const unsigned int *vr_out, size_t n_out, const unsigned int *vr_sat, size_t n_sat,
                 double *real_out, int *sat_out, double *times, int *status)
{
    do_step_fn step = (do_step_fn)do_step;
    get_real_fn real = (get_real_fn)get_real;
    get_bool_fn flag = (get_bool_fn)get_bool;
    for (int i = 0; i < n; i++) {
        int st = step(comp, t, h, 1);
        if (st > 1) {
            *status = st;
            return i;
        }
        t = t + h;
        times[i] = t;
        real(comp, vr_out, n_out, real_out + (size_t)i * n_out);
        flag(comp, vr_sat, n_sat, sat_out + (size_t)i * n_sat);
    }
    *status = 0;
    return n;
}
