/* StageServo physics in plain C99 (no FMI types).
 *
 * One Model holds four axes (X, Y, Z linear on lead screws; THETA a geared
 * rotary chuck).  Each axis: current-mode amplifier -> DC-equivalent brushless
 * motor -> rigid transmission -> load with Coulomb + viscous friction (gravity
 * on Z); an incremental encoder on the motor; a PMAC-style PID closed at
 * pid_rate_hz with velocity/acceleration feed-forward.  Equations: see model.c
 * and docs/stage_model.md.  SI units throughout (m, s, rad, A, V, kg, N).
 *
 * Time grid: PID tick j happens at t_j = t_start + j / pid_rate_hz.  The
 * plant state is committed only on that grid (k_plant ticks integrated); the
 * controller of tick j uses the inputs in effect at t_j (set at a
 * communication point <= t_j).  Hence the trajectory does not depend on the
 * communication step, and outputs at a communication point between two ticks
 * are the values at the last tick at or before it.
 */
#ifndef STAGESERVO_MODEL_H
#define STAGESERVO_MODEL_H

#include <stddef.h>
#include <stdint.h>
#include "config.h"

typedef struct {
    double p[N_AXIS_PARAMS];      /* indexed by AxisParamField, SI units as listed in config.h */
} AxisParams;

typedef struct {
    double g[N_GLOBAL_PARAMS];    /* indexed by GlobalParamField */
    int substeps;                 /* plant sub-steps per PID tick */
    AxisParams axis[N_AXES];
} ModelParams;

/* Constants derived from the parameters once, at initialization. */
typedef struct {
    double r;            /* load displacement per motor radian: pitch/(2 pi) or 1/gear, m/rad (rad/rad) */
    double M;            /* equivalent inertia at the load coordinate: m + J_rotor / r^2 */
    double kf;           /* load force per ampere: Kt / r, N/A (N m/A) */
    double b;            /* equivalent viscous coefficient at the load: b_slide + b_motor / r^2 */
    double ke_r;         /* back-EMF per load velocity: Ke / r, V s/m */
    double F_load;       /* constant load force (gravity on Z: -m g), N */
    double Fc_dt;        /* Coulomb impulse bound per sub-step, N s */
    double inv_M_bdt;    /* 1 / (M + b dt) */
    double q, inv_q;     /* encoder count size at the load (m or rad) and its inverse */
    double R, L, Llam, lam, Vs, i_max;
    double decay;        /* exp(-lam dt), current-loop decay per sub-step */
    double decay_int;    /* (1 - decay) / lam, for the exact current integral */
    double dt_L, inv_1_RdtL;
    double v_max, a_max, kp, ki, kd, kvff, kaff;
    double L_thermal;
} AxisConst;

/* Time-optimal trapezoid from (x0, v0) to a target (position mode). */
typedef struct {
    double x0, target, sigma, u0, up, a, t1, t2, t3, s1, s2, D;
    int64_t tick0;
    int valid;
} Trapezoid;

typedef struct {
    /* plant, committed at t_{k_plant} */
    double x;            /* screw (encoder-side) load position, m (rad) */
    double v;            /* load velocity */
    double i;            /* motor current, A */
    /* controller */
    int64_t count;       /* encoder count sampled at the last tick */
    int64_t count_prev;
    double x_sp, v_sp;   /* set-point at the next tick */
    double x_sp_used;    /* set-point of the last evaluated tick */
    double integ;        /* integral of the following error, m s */
    double i_cmd;        /* current command, held until the next tick */
    int sat_cmd;         /* command clipped at i_max at the last tick */
    int sat_volt;        /* voltage limit hit during the last integrated tick */
    int mode_prev;
    Trapezoid plan;
} AxisState;

typedef struct {
    ModelParams par;
    AxisConst c[N_AXES];
    AxisState s[N_AXES];
    double v_cmd[N_AXES];     /* inputs */
    double x_target[N_AXES];
    int mode[N_AXES];
    int64_t k_ctrl;           /* PID ticks evaluated */
    int64_t k_plant;          /* PID intervals integrated: plant is at t_start + k_plant T */
    double T;                 /* PID period, s */
    double dt;                /* plant sub-step, s */
    double dT_amp, tau_thermal, alpha;
} Model;

/* Names of the parameters, as in modelDescription.xml ("x.mass", "pid_rate_hz", ...);
   NULL for a slot that an axis does not have (theta.L_thermal). */
const char *model_axis_param_name(int axis, int field);
const char *model_global_param_name(int field);
extern const char *const model_axis_names[N_AXES];

/* Fill the defaults (the probe station of docs/stage_model.md). */
void model_default_params(ModelParams *par);

/* Check every parameter; on the first bad one write a message naming it, its value
   and the allowed range into msg and return nonzero. */
int model_validate(const ModelParams *par, char *msg, size_t msg_len);

/* Derive constants and set the initial state: at rest at x = 0, set-points at 0,
   Z's integrator and current preloaded to hold the gravity load. */
void model_init(Model *m);

/* Run all PID ticks with t_j < t_end_rel and integrate the plant to the last
   grid point t_k <= t_end_rel (times relative to the start time, s). */
void model_advance(Model *m, double t_end_rel);

/* Real outputs in config.h order (x_true, x_enc, v, following_error, current; 4 each)
   and the saturation flags. */
void model_outputs(const Model *m, double real_out[N_REAL_OUTPUTS], int saturated[N_AXES]);

#endif /* STAGESERVO_MODEL_H */
