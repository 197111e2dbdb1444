/* ManipulatorXYZ as the model of the FMI wrappers (fmu_api.h). */
#ifndef FMU_MODEL_H
#define FMU_MODEL_H

#include "manipulator_model.h"

typedef ManipulatorModel FmuModel;

#define FMU_MODEL_IDENTIFIER MX_MODEL_IDENTIFIER
#define FMU_GUID MX_GUID
#define FMU_FIXED_COMM_STEP MX_FIXED_COMM_STEP

#endif /* FMU_MODEL_H */
