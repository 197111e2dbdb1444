/* PiezoXY variable access by value reference: the fmu_api.h functions of the
 * FMI 2.0 and FMI 3.0 wrappers (which variable a value reference is, whether it
 * may be set now, and its value).  Values are in the units of modelDescription.xml
 * (mm, mm/s, Hz, nm). */
#ifndef PIEZO_ACCESS_H
#define PIEZO_ACCESS_H

#include "fmu_api.h"

/* Name of the variable with this value reference, or NULL. */
const char *pz_variable_name(unsigned vr);

#endif /* PIEZO_ACCESS_H */
