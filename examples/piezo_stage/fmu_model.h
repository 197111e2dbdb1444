/* PiezoXY as the model of the FMI wrappers (fmu_api.h). */
#ifndef FMU_MODEL_H
#define FMU_MODEL_H

#include "piezo_model.h"

typedef PiezoModel FmuModel;

#define FMU_MODEL_IDENTIFIER PZ_MODEL_IDENTIFIER
#define FMU_GUID PZ_GUID
#define FMU_FIXED_COMM_STEP PZ_FIXED_COMM_STEP

#endif /* FMU_MODEL_H */
