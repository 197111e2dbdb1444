/* PiezoXY physics in plain C99 (no FMI types).
 *
 * Two independent axes (X, Y) of a closed-loop piezo positioning stage, each
 * seen from outside as its position control loop:
 *
 *   u_c = clamp(u, -travel, +travel)        commanded set-point u clamped to the travel, mm
 *   r' = slew * sign(u_c - r) while r != u_c  slew-limited set-point r, mm (then r = u_c)
 *   x'' = wn^2 (r - x) - 2 zeta wn x'       closed-loop 2nd-order response, mm
 *   |x| <= travel                           inelastic hard stops (x clamped, outward x' = 0)
 *   encoder = q * floor(x / q + 1/2)        q = encoder_resolution_nm * 1e-6 mm (q = 0: unquantized)
 * Units: mm, s, mm/s, Hz (wn = 2 pi omega_n_hz rad/s).
 *
 * Integration: fixed internal step PZ_INTERNAL_STEP (the last step of an
 * advance is shortened to land on the requested time).  Within a step the
 * set-point is piecewise linear (a ramp at +-slew and/or a constant), and each
 * linear piece is propagated with the exact solution of the 2nd-order model
 * (free response plus slope times the unit-ramp response, the latter summed as a
 * Taylor series for short pieces, where its closed form cancels),
 * so the trajectory is the exact continuous-time one for inputs held between
 * communication points, whatever the communication step.  The internal step
 * only sets how often the hard stop is checked (and counts "ticks").
 */
#ifndef PIEZO_MODEL_H
#define PIEZO_MODEL_H

#include <stddef.h>
#include <stdint.h>
#include "piezo_config.h"

typedef struct {
    double omega_n_hz;            /* closed-loop natural frequency, Hz (> 0) */
    double zeta;                  /* damping ratio, 1 (>= 0) */
    double slew_mm_s;             /* set-point slew-rate limit, mm/s (> 0, +inf = none) */
    double travel_mm;             /* travel is [-travel_mm, +travel_mm], mm (> 0) */
    double encoder_resolution_nm; /* encoder count size, nm (>= 0, 0 = unquantized) */
} PiezoParams;

typedef struct {
    double x;        /* position, mm */
    double v;        /* velocity, mm/s */
    double r;        /* slew-limited set-point, mm */
    int at_stop;     /* 1 if x sits on a hard stop */
} PiezoAxis;

/* Propagation over one piece of tau seconds: free-response matrix phi (row-major
   [x; x'] -> [x; x']) and the response g (s), h (1) to a unit-slope set-point ramp from rest. */
typedef struct {
    double phi[4];
    double g, h;
} PiezoPieceCoeffs;

typedef struct {
    PiezoParams par;
    double setpoint[PZ_N_AXES];   /* inputs u, mm */
    PiezoAxis ax[PZ_N_AXES];
    /* derived at initialization */
    double wn;                    /* rad/s */
    double q_mm;                  /* encoder count size, mm */
    PiezoPieceCoeffs step_coeffs; /* over one full internal step */
    int64_t ticks;                /* internal steps (full or shortened) executed */
} PiezoModel;

/* Defaults: 60 Hz, zeta 0.7, 20 mm/s, +-0.1 mm travel, 1 nm encoder. */
void piezo_default_params(PiezoParams *par);

/* Check all parameters; on the first bad one write "parameter <name><suffix> = value is invalid:
   allowed ..." into msg and return nonzero (suffix: "" or the axis of a multi-axis model, "_z"). */
int piezo_validate(const PiezoParams *par, const char *suffix, char *msg, size_t msg_len);

/* Derive constants and start at rest on the (clamped) set-points. */
void piezo_init(PiezoModel *m);

/* Advance the model by h >= 0 seconds. */
void piezo_advance(PiezoModel *m, double h);

/* Outputs, mm. */
double piezo_position(const PiezoModel *m, int axis);
double piezo_encoder(const PiezoModel *m, int axis);
int piezo_at_limit(const PiezoModel *m, int axis);
double piezo_omega_n_rad_s(const PiezoParams *par);

/* Free response of x'' = -wn^2 x - 2 zeta wn x' over t seconds:
   [x; x'](t) = [phi0 phi1; phi2 phi3] [x; x'](0). */
void piezo_free_response(double wn, double zeta, double t, double phi[4]);

#endif /* PIEZO_MODEL_H */
