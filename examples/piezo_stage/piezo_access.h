/* PiezoXY variable access by value reference, shared by the FMI 2.0 and FMI 3.0
 * wrappers: which variable a value reference is, whether it may be set now, and
 * its value.  Values are in the units of modelDescription.xml (mm, mm/s, Hz, nm). */
#ifndef PIEZO_ACCESS_H
#define PIEZO_ACCESS_H

#include <stddef.h>
#include <stdint.h>
#include "piezo_model.h"

typedef enum { PZ_OK = 0, PZ_ERROR = 1 } PzResult;

/* Name of the variable with this value reference, or NULL. */
const char *pz_variable_name(unsigned vr);

/* Float (Real) variables: inputs, outputs, parameters, omega_n_rad_s and (FMI 3) time.
   configuring != 0 while fixed parameters may still change (before initialization ends).
   On failure write a message into msg and return PZ_ERROR. */
PzResult pz_get_float(const PiezoModel *m, unsigned vr, double time, double *value, char *msg, size_t n);
PzResult pz_set_float(PiezoModel *m, unsigned vr, double value, int configuring, char *msg, size_t n);

/* Integer output ticks; Boolean outputs at_limit_x / at_limit_y. */
PzResult pz_get_int(const PiezoModel *m, unsigned vr, int32_t *value, char *msg, size_t n);
PzResult pz_get_bool(const PiezoModel *m, unsigned vr, int *value, char *msg, size_t n);

#endif /* PIEZO_ACCESS_H */
