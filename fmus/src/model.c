/* StageServo physics: plain C99, no FMI types.  See model.h for the time grid.
 *
 * Per axis, at the load coordinate x (m, or rad for theta), with r the load
 * displacement per motor radian (pitch / 2 pi, or 1 / gear):
 *
 *   amplifier (current mode): command i_cmd from the PID, clipped to +-i_max;
 *     its current loop asks for  V* = L lam (i_cmd - i) + R i + (Ke/r) v,
 *     which gives  di/dt = lam (i_cmd - i)  while |V*| <= v_supply; otherwise
 *     V = +-v_supply and  L di/dt = V - R i - (Ke/r) v  (voltage saturation).
 *   mechanics (rigid):  M dv/dt = (Kt/r) i - b v - F_c sgn(v) + F_load,
 *     M = m + J_rotor / r^2,  b = b_slide + b_motor / r^2,  F_load = -m g on Z.
 *   encoder on the motor: count = floor(x / q), q = 1e-3 / counts_per_mm
 *     (theta: 2 pi / (counts_per_rev * gear)); the PID sees count * q only.
 *   PID (PMAC style) at tick j, e = x_sp - count q:
 *     u = kp e + ki I - kd v_meas + kvff v_ff + kaff a_sp,   i_cmd = clip(u, i_max),
 *     v_meas = (count_j - count_{j-1}) q / T,  v_ff = (x_sp_j - x_sp_{j-1}) / T
 *     (both backward differences over the last cycle, as PMAC forms them), and
 *     a_sp the set-point acceleration over the coming cycle [t_j, t_{j+1}],
 *     I += e T unless the output is clipped and e pushes further (conditional
 *     integration anti-windup).
 *   thermal growth (output only; the encoder on the motor does not see it):
 *     x_true = x + alpha (L_thermal + x) dT(t),  dT(t) = dT_amp (1 - exp(-t/tau)).
 *
 * Integration of one PID interval: `substeps` fixed sub-steps dt = T / substeps.
 * The current is advanced exactly (exponential) while the amplifier is not
 * voltage limited, and by backward Euler when it is; the drive impulse uses the
 * exact integral of the current over the sub-step; the velocity is implicit in
 * the viscous term and uses a time-stepping Coulomb law (if the impulse of all
 * other forces cannot overcome F_c dt the slide sticks with v = 0 exactly, so a
 * standstill does not chatter); the position uses the trapezoidal rule.
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "model.h"
#include "defaults.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

const char *const model_axis_names[N_AXES] = { "x", "y", "z", "theta" };

const char *model_axis_param_name(int axis, int field)
{
    if (axis < 0 || axis >= N_AXES || field < 0 || field >= N_AXIS_PARAMS) return NULL;
    return axis_param_names[axis][field];
}

const char *model_global_param_name(int field)
{
    if (field < 0 || field >= N_GLOBAL_PARAMS) return NULL;
    return global_param_names[field];
}

void model_default_params(ModelParams *par)
{
    memcpy(par->g, default_global_params, sizeof par->g);
    for (int a = 0; a < N_AXES; a++) memcpy(par->axis[a].p, default_axis_params[a], sizeof par->axis[a].p);
    par->substeps = DEFAULT_SUBSTEPS;
}

/* ---------------------------------------------------------------- validation */

enum { POSITIVE, NONNEGATIVE, ANY };

static int check(double value, int kind, double upper, const char *name, const char *unit,
                 char *msg, size_t n)
{
    int ok = isfinite(value);
    const char *rule = "a finite number";
    if (ok && kind == POSITIVE) { ok = value > 0.0; rule = "> 0"; }
    if (ok && kind == NONNEGATIVE) { ok = value >= 0.0; rule = ">= 0"; }
    if (ok && upper > 0.0 && fabs(value) > upper) { ok = 0; }
    if (ok) return 0;
    if (upper > 0.0)
        snprintf(msg, n, "parameter %s = %g is invalid: allowed %s and at most %g (%s)", name, value,
                 kind == ANY ? "magnitude" : rule, upper, unit);
    else
        snprintf(msg, n, "parameter %s = %g is invalid: allowed %s (%s)", name, value, rule, unit);
    return 1;
}

int model_validate(const ModelParams *par, char *msg, size_t n)
{
    static const struct { int kind; double upper; } axis_rule[N_AXIS_PARAMS] = {
        [AP_R] = { POSITIVE, 0 }, [AP_L] = { POSITIVE, 0 }, [AP_KT] = { POSITIVE, 0 },
        [AP_J_ROTOR] = { NONNEGATIVE, 0 }, [AP_B_MOTOR] = { NONNEGATIVE, 0 },
        [AP_I_MAX] = { POSITIVE, 0 }, [AP_V_SUPPLY] = { POSITIVE, 0 },
        [AP_F_CURRENT_LOOP] = { POSITIVE, 0 }, [AP_TRANSMISSION] = { POSITIVE, 0 },
        [AP_LOAD] = { POSITIVE, 0 }, [AP_COULOMB] = { NONNEGATIVE, 0 }, [AP_VISCOUS] = { NONNEGATIVE, 0 },
        [AP_COUNTS] = { POSITIVE, 0 }, [AP_V_MAX] = { POSITIVE, 0 }, [AP_A_MAX] = { POSITIVE, 0 },
        [AP_KP] = { NONNEGATIVE, 0 }, [AP_KI] = { NONNEGATIVE, 0 }, [AP_KD] = { NONNEGATIVE, 0 },
        [AP_KVFF] = { ANY, 0 }, [AP_KAFF] = { ANY, 0 }, [AP_L_THERMAL] = { NONNEGATIVE, 0 },
    };
    static const struct { int kind; double upper; const char *unit; } global_rule[N_GLOBAL_PARAMS] = {
        [GP_PID_RATE_HZ] = { POSITIVE, 1e6, "Hz" }, [GP_ALPHA] = { NONNEGATIVE, 1e-3, "1/K" },
        [GP_DT_AMP] = { ANY, 500.0, "K" }, [GP_TAU_THERMAL] = { POSITIVE, 0, "s" },
        [GP_GRAVITY] = { NONNEGATIVE, 0, "m/s2" },
    };
    for (int f = 0; f < N_GLOBAL_PARAMS; f++)
        if (check(par->g[f], global_rule[f].kind, global_rule[f].upper, global_param_names[f],
                  global_rule[f].unit, msg, n)) return 1;
    if (par->substeps < 1 || par->substeps > 64) {
        snprintf(msg, n, "parameter substeps = %d is invalid: allowed 1 to 64", par->substeps);
        return 1;
    }
    for (int a = 0; a < N_AXES; a++)
        for (int f = 0; f < N_AXIS_PARAMS; f++) {
            if (!axis_param_names[a][f]) continue;
            if (check(par->axis[a].p[f], axis_rule[f].kind, axis_rule[f].upper, axis_param_names[a][f],
                      axis_param_units[a][f], msg, n)) return 1;
        }
    return 0;
}

/* ------------------------------------------------------------ initialization */

void model_init(Model *m)
{
    const ModelParams *par = &m->par;
    m->T = 1.0 / par->g[GP_PID_RATE_HZ];
    m->dt = m->T / par->substeps;
    m->alpha = par->g[GP_ALPHA];
    m->dT_amp = par->g[GP_DT_AMP];
    m->tau_thermal = par->g[GP_TAU_THERMAL];
    m->k_ctrl = 0;
    m->k_plant = 0;
    const double dt = m->dt;
    for (int a = 0; a < N_AXES; a++) {
        const double *p = par->axis[a].p;
        AxisConst *c = &m->c[a];
        const int rotary = (a == AXIS_THETA);
        c->r = rotary ? 1.0 / p[AP_TRANSMISSION] : p[AP_TRANSMISSION] / (2.0 * M_PI);
        c->M = p[AP_LOAD] + p[AP_J_ROTOR] / (c->r * c->r);
        c->kf = p[AP_KT] / c->r;
        c->b = p[AP_VISCOUS] + p[AP_B_MOTOR] / (c->r * c->r);
        c->ke_r = p[AP_KT] / c->r;
        c->F_load = (a == AXIS_Z) ? -p[AP_LOAD] * par->g[GP_GRAVITY] : 0.0;
        c->Fc_dt = p[AP_COULOMB] * dt;
        c->inv_M_bdt = 1.0 / (c->M + c->b * dt);
        c->q = rotary ? 2.0 * M_PI / (p[AP_COUNTS] * p[AP_TRANSMISSION]) : 1e-3 / p[AP_COUNTS];
        c->inv_q = 1.0 / c->q;
        c->R = p[AP_R];
        c->L = p[AP_L];
        c->lam = 2.0 * M_PI * p[AP_F_CURRENT_LOOP];
        c->Llam = c->L * c->lam;
        c->Vs = p[AP_V_SUPPLY];
        c->i_max = p[AP_I_MAX];
        c->decay = exp(-c->lam * dt);
        c->decay_int = (1.0 - c->decay) / c->lam;
        c->dt_L = dt / c->L;
        c->inv_1_RdtL = 1.0 / (1.0 + dt * c->R / c->L);
        c->v_max = p[AP_V_MAX];
        c->a_max = p[AP_A_MAX];
        c->kp = p[AP_KP];
        c->ki = p[AP_KI];
        c->kd = p[AP_KD];
        c->kvff = p[AP_KVFF];
        c->kaff = p[AP_KAFF];
        c->L_thermal = rotary ? 0.0 : p[AP_L_THERMAL];

        AxisState *s = &m->s[a];
        memset(s, 0, sizeof *s);
        /* Start servoed at rest: the current (and, if ki > 0, the integrator) already
           holds the constant load, so Z does not sag at t = 0. */
        double i_hold = -c->F_load / c->kf;
        if (fabs(i_hold) > c->i_max) i_hold = copysign(c->i_max, i_hold);
        s->i = i_hold;
        s->i_cmd = i_hold;
        s->integ = (c->ki > 0.0) ? i_hold / c->ki : 0.0;
        s->mode_prev = m->mode[a];
        if (m->mode[a] == 1) {
            /* a position-mode axis starts at rest on its target's way: planned at tick 0 */
            s->plan.valid = 0;
        }
    }
}

/* ------------------------------------------------------------ set-point: trapezoid */

/* Plan the time-optimal move from (x0, v0) to target with |v| <= vmax, |a| <= amax.
   Direction sigma = sign(d - d_stop), d_stop = v0 |v0| / (2 amax); in that direction
   (u = sigma v): accelerate from u0 to up, cruise at up, decelerate to 0, with
   up^2 = amax D + u0^2 / 2 (D = sigma d) capped at vmax. */
static void plan_move(Trapezoid *t, double x0, double v0, double target, double vmax, double amax, int64_t tick0)
{
    const double d = target - x0;
    const double d_stop = v0 * fabs(v0) / (2.0 * amax);
    double sigma = (d - d_stop > 0.0) ? 1.0 : (d - d_stop < 0.0) ? -1.0 : (v0 >= 0.0 ? 1.0 : -1.0);
    t->x0 = x0;
    t->target = target;
    t->sigma = sigma;
    t->a = amax;
    t->tick0 = tick0;
    t->valid = 1;
    t->u0 = sigma * v0;
    t->D = sigma * d;
    double up2 = amax * t->D + 0.5 * t->u0 * t->u0;
    double up = sqrt(up2 > 0.0 ? up2 : 0.0);
    if (up < t->u0) up = t->u0; /* rounding guard */
    if (up > vmax) up = vmax;
    t->up = up;
    t->t1 = (up - t->u0) / amax;
    t->s1 = (up * up - t->u0 * t->u0) / (2.0 * amax);
    t->t3 = up / amax;
    const double s3 = up * up / (2.0 * amax);
    t->s2 = t->D - t->s1 - s3;
    if (t->s2 < 0.0) t->s2 = 0.0;
    t->t2 = (up > 0.0) ? t->s2 / up : 0.0;
}

static void plan_eval(const Trapezoid *t, double tau, double *x, double *v)
{
    double s, u;
    const double a = t->a;
    if (tau < t->t1) {
        u = t->u0 + a * tau;
        s = t->u0 * tau + 0.5 * a * tau * tau;
    } else if (tau < t->t1 + t->t2) {
        const double tt = tau - t->t1;
        u = t->up;
        s = t->s1 + t->up * tt;
    } else if (tau < t->t1 + t->t2 + t->t3) {
        const double tt = tau - t->t1 - t->t2;
        u = t->up - a * tt;
        s = t->s1 + t->s2 + t->up * tt - 0.5 * a * tt * tt;
    } else {
        *x = t->target;
        *v = 0.0;
        return;
    }
    *x = t->x0 + t->sigma * s;
    *v = t->sigma * u;
}

/* ------------------------------------------------------------ one PID tick */

static void controller_tick(Model *m)
{
    const double T = m->T;
    const int64_t j = m->k_ctrl;
    for (int a = 0; a < N_AXES; a++) {
        const AxisConst *c = &m->c[a];
        AxisState *s = &m->s[a];
        const double x_sp = s->x_sp, v_sp = s->v_sp;
        double x_next, v_next;
        if (m->mode[a] == 1) {
            if (!s->plan.valid || s->mode_prev != 1 || s->plan.target != m->x_target[a])
                plan_move(&s->plan, x_sp, v_sp, m->x_target[a], c->v_max, c->a_max, j);
            plan_eval(&s->plan, (double)(j + 1 - s->plan.tick0) * T, &x_next, &v_next);
        } else {
            /* PMAC jog: clamp the command, slew the set-point velocity at a_max. */
            double vt = m->v_cmd[a];
            if (vt > c->v_max) vt = c->v_max;
            if (vt < -c->v_max) vt = -c->v_max;
            double dv = vt - v_sp;
            const double dv_max = c->a_max * T;
            if (dv > dv_max) dv = dv_max;
            if (dv < -dv_max) dv = -dv_max;
            v_next = v_sp + dv;
            x_next = x_sp + (v_sp + 0.5 * dv) * T;
            s->plan.valid = 0;
        }
        s->mode_prev = m->mode[a];
        const double a_sp = (v_next - v_sp) / T;

        /* encoder sample at t_j (plant is at t_j here) */
        const int64_t count = (int64_t)floor(s->x * c->inv_q);
        const double e = x_sp - (double)count * c->q;
        const double v_meas = (j == 0) ? 0.0 : (double)(count - s->count) * c->q / T;
        /* commanded velocity as PMAC forms it, the set-point difference over the last
           cycle, so that it is timed like the measured velocity it is compared with */
        const double v_ff = (j == 0) ? v_sp : (x_sp - s->x_sp_used) / T;
        const double u = c->kp * e + c->ki * s->integ - c->kd * v_meas + c->kvff * v_ff + c->kaff * a_sp;
        double i_cmd = u;
        int sat = 0;
        if (i_cmd > c->i_max) { i_cmd = c->i_max; sat = 1; }
        if (i_cmd < -c->i_max) { i_cmd = -c->i_max; sat = 1; }
        if (!(sat && e * u > 0.0)) s->integ += e * T;
        s->count_prev = s->count;
        s->count = count;
        s->i_cmd = i_cmd;
        s->sat_cmd = sat;
        s->x_sp_used = x_sp;
        s->x_sp = x_next;
        s->v_sp = v_next;
    }
    m->k_ctrl++;
}

/* ------------------------------------------------------------ one plant interval */

static void plant_interval(Model *m)
{
    const int n = m->par.substeps;
    const double dt = m->dt, half_dt = 0.5 * m->dt;
    for (int a = 0; a < N_AXES; a++) {
        const AxisConst *c = &m->c[a];
        AxisState *s = &m->s[a];
        double x = s->x, v = s->v, i = s->i;
        const double ic = s->i_cmd;
        int sat_volt = 0;
        for (int k = 0; k < n; k++) {
            const double v_des = c->Llam * (ic - i) + c->R * i + c->ke_r * v;
            double i_new, i_int;
            const double i_exp = ic + (i - ic) * c->decay;
            if (fabs(v_des) <= c->Vs) {
                i_new = i_exp;
                i_int = ic * dt + (i - ic) * c->decay_int;
            } else {
                const double V = copysign(c->Vs, v_des);
                i_new = (i + c->dt_L * (V - c->ke_r * v)) * c->inv_1_RdtL;
                /* a limited voltage cannot make the current move faster than the loop asks */
                if (V > 0.0 ? i_new > i_exp : i_new < i_exp) i_new = i_exp;
                i_int = half_dt * (i + i_new);
                sat_volt = 1;
            }
            double p = c->M * v + c->kf * i_int + c->F_load * dt;
            double v_new;
            if (fabs(p) <= c->Fc_dt) {
                v_new = 0.0; /* stick */
            } else {
                p -= copysign(c->Fc_dt, p);
                v_new = p * c->inv_M_bdt;
            }
            x += half_dt * (v + v_new);
            v = v_new;
            i = i_new;
        }
        s->x = x;
        s->v = v;
        s->i = i;
        s->sat_volt = sat_volt;
    }
    m->k_plant++;
}

/* ------------------------------------------------------------ stepping */

void model_advance(Model *m, double t_end_rel)
{
    /* Tick j lies at j T.  A communication time within 1e-6 of a tick counts as on it,
       so that accumulated rounding of the master's time cannot add or drop a tick. */
    const double xt = t_end_rel / m->T;
    const int64_t n_plant = (int64_t)floor(xt + 1e-6); /* grid points <= t_end */
    const int64_t n_ctrl = (int64_t)ceil(xt - 1e-6);   /* ticks with t_j < t_end */
    while (m->k_plant < n_plant) {
        if (m->k_ctrl == m->k_plant) controller_tick(m);
        plant_interval(m);
    }
    if (m->k_ctrl < n_ctrl && m->k_ctrl == m->k_plant) controller_tick(m);
}

void model_outputs(const Model *m, double out[N_REAL_OUTPUTS], int saturated[N_AXES])
{
    const double t = (double)m->k_plant * m->T;
    const double dT = (m->dT_amp != 0.0) ? m->dT_amp * (1.0 - exp(-t / m->tau_thermal)) : 0.0;
    const int pending = (m->k_ctrl > m->k_plant);
    for (int a = 0; a < N_AXES; a++) {
        const AxisConst *c = &m->c[a];
        const AxisState *s = &m->s[a];
        const double x_enc = floor(s->x * c->inv_q) * c->q;
        const double x_sp = pending ? s->x_sp_used : s->x_sp;
        out[0 * N_AXES + a] = s->x + m->alpha * (c->L_thermal + s->x) * dT * (a != AXIS_THETA);
        out[1 * N_AXES + a] = x_enc;
        out[2 * N_AXES + a] = s->v;
        out[3 * N_AXES + a] = x_sp - x_enc;
        out[4 * N_AXES + a] = s->i;
        saturated[a] = s->sat_cmd || s->sat_volt;
    }
}
