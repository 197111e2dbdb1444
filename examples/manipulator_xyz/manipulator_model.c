/* ManipulatorXYZ physics: see manipulator_model.h for the equations. */
#include <math.h>
#include <stdio.h>

#include "manipulator_model.h"

static const char *const AXIS_SUFFIX[MX_N_AXES] = { "_x", "_y", "_z" };

void manipulator_default_params(ManipulatorModel *m)
{
    static const double wn_hz[MX_N_AXES] = { 40.0, 40.0, 25.0 };
    static const double zeta[MX_N_AXES] = { 0.8, 0.8, 0.9 };
    static const double slew[MX_N_AXES] = { 5.0, 5.0, 2.0 };
    static const double travel[MX_N_AXES] = { 0.15, 0.15, 0.1 };
    static const double drift[MX_N_AXES] = { 1.5, -1.0, 0.4 };
    for (int a = 0; a < MX_N_AXES; a++) {
        PiezoParams *p = &m->ax[a].par;
        p->omega_n_hz = wn_hz[a];
        p->zeta = zeta[a];
        p->slew_mm_s = slew[a];
        p->travel_mm = travel[a];
        p->encoder_resolution_nm = 2.0;
        m->drift_um[a] = drift[a];
        m->drift_tau_s[a] = 10.0;
    }
}

int manipulator_validate(const ManipulatorModel *m, char *msg, size_t n)
{
    for (int a = 0; a < MX_N_AXES; a++) {
        if (piezo_validate(&m->ax[a].par, AXIS_SUFFIX[a], msg, n)) return 1;
        if (!isfinite(m->drift_um[a])) {
            snprintf(msg, n, "parameter drift_um%s = %g is invalid: allowed a finite number (um)", AXIS_SUFFIX[a],
                     m->drift_um[a]);
            return 1;
        }
        if (!(isfinite(m->drift_tau_s[a]) && m->drift_tau_s[a] > 0.0)) {
            snprintf(msg, n, "parameter drift_tau_s%s = %g is invalid: allowed a finite number > 0 (s)",
                     AXIS_SUFFIX[a], m->drift_tau_s[a]);
            return 1;
        }
    }
    return 0;
}

void manipulator_init(ManipulatorModel *m)
{
    for (int a = 0; a < MX_N_AXES; a++) piezo_init(&m->ax[a]);
    m->t = 0.0;
}

void manipulator_advance(ManipulatorModel *m, double h)
{
    if (!(h > 0.0)) return;
    for (int a = 0; a < MX_N_AXES; a++) piezo_advance(&m->ax[a], h);
    m->t += h;
}

double manipulator_drift(const ManipulatorModel *m, int a)
{
    return m->drift_um[a] * 1e-3 * -expm1(-m->t / m->drift_tau_s[a]);
}

double manipulator_position(const ManipulatorModel *m, int a)
{
    return piezo_position(&m->ax[a], 0) + manipulator_drift(m, a);
}

double manipulator_encoder(const ManipulatorModel *m, int a)
{
    return piezo_encoder(&m->ax[a], 0);
}

int manipulator_at_limit(const ManipulatorModel *m, int a)
{
    return piezo_at_limit(&m->ax[a], 0);
}
