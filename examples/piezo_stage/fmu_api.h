/* The model API that the FMI wrappers fmi2_cosim.c and fmi3_cosim.c call.
 *
 * Each FMU source folder that builds with those wrappers provides, in its own
 * fmu_model.h, the model type FmuModel (a plain struct: the FMU state snapshot
 * copies it by value) and the macros FMU_MODEL_IDENTIFIER, FMU_GUID (FMI 2 GUID,
 * FMI 3 instantiationToken) and FMU_FIXED_COMM_STEP (s; 0 = any communication
 * step), and defines the functions below in its C.  Values cross this API in
 * the units of the folder's model descriptions.
 */
#ifndef FMU_API_H
#define FMU_API_H

#include <stddef.h>
#include <stdint.h>
#include "fmu_model.h"

typedef enum { FMU_OK = 0, FMU_ERROR = 1 } FmuResult;

/* Parameters to their start values (m has been zeroed). */
void fmu_defaults(FmuModel *m);

/* Check all parameters; on the first bad one write "parameter name = value is invalid: allowed ..."
   into msg and return nonzero. */
int fmu_validate(const FmuModel *m, char *msg, size_t n);

/* Derive constants and start at rest on the (clamped) inputs. */
void fmu_init(FmuModel *m);

/* Advance the model by h >= 0 seconds. */
void fmu_advance(FmuModel *m, double h);

/* Float (Real) variables: inputs, outputs, parameters, calculated parameters and (FMI 3) time.
   configuring != 0 while fixed parameters may still change (before initialization ends).
   On failure write a message into msg and return FMU_ERROR. */
FmuResult fmu_get_float(const FmuModel *m, unsigned vr, double time, double *value, char *msg, size_t n);
FmuResult fmu_set_float(FmuModel *m, unsigned vr, double value, int configuring, char *msg, size_t n);

/* Integer (Int32) and Boolean outputs. */
FmuResult fmu_get_int(const FmuModel *m, unsigned vr, int32_t *value, char *msg, size_t n);
FmuResult fmu_get_bool(const FmuModel *m, unsigned vr, int *value, char *msg, size_t n);

#endif /* FMU_API_H */
