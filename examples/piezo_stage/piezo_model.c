/* PiezoXY physics: see piezo_model.h for the equations. */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "piezo_model.h"

#ifndef M_PI
#define M_PI 3.14159265358979323846
#endif

void piezo_default_params(PiezoParams *par)
{
    par->omega_n_hz = 60.0;
    par->zeta = 0.7;
    par->slew_mm_s = 20.0;
    par->travel_mm = 0.1;
    par->encoder_resolution_nm = 1.0;
}

double piezo_omega_n_rad_s(const PiezoParams *par)
{
    return 2.0 * M_PI * par->omega_n_hz;
}

static int bad(char *msg, size_t n, const char *name, const char *suffix, double value, const char *rule)
{
    snprintf(msg, n, "parameter %s%s = %g is invalid: allowed %s", name, suffix, value, rule);
    return 1;
}

int piezo_validate(const PiezoParams *p, const char *suffix, char *msg, size_t n)
{
    if (!(isfinite(p->omega_n_hz) && p->omega_n_hz > 0.0 && p->omega_n_hz <= 1e5))
        return bad(msg, n, "omega_n_hz", suffix, p->omega_n_hz, "0 < omega_n_hz <= 1e5 (Hz)");
    if (!(isfinite(p->zeta) && p->zeta >= 0.0 && p->zeta <= 100.0))
        return bad(msg, n, "zeta", suffix, p->zeta, "0 <= zeta <= 100");
    if (!(p->slew_mm_s > 0.0)) /* also rejects NaN; +inf means no slew limit */
        return bad(msg, n, "slew_mm_s", suffix, p->slew_mm_s, "> 0 (mm/s; inf = no limit)");
    if (!(isfinite(p->travel_mm) && p->travel_mm > 0.0))
        return bad(msg, n, "travel_mm", suffix, p->travel_mm, "a finite number > 0 (mm)");
    if (!(isfinite(p->encoder_resolution_nm) && p->encoder_resolution_nm >= 0.0))
        return bad(msg, n, "encoder_resolution_nm", suffix, p->encoder_resolution_nm, "a finite number >= 0 (nm; 0 = unquantized)");
    return 0;
}

/* e^{A t} for A = [0 1; -wn^2 -2 zeta wn].  Write A = sigma I + N with
   sigma = -zeta wn, N = [zeta wn 1; -wn^2 -zeta wn]; N^2 = k I, k = wn^2 (zeta^2 - 1),
   so e^{A t} = e^{sigma t} (c I + s N) with c = cosh(sqrt(k) t), s = sinh(sqrt(k) t)/sqrt(k)
   (cos / sin for k < 0, a series near k t^2 = 0). */
void piezo_free_response(double wn, double zeta, double t, double phi[4])
{
    const double k = wn * wn * (zeta * zeta - 1.0);
    const double kt2 = k * t * t;
    double c, s;
    if (fabs(kt2) < 1e-6) {
        c = 1.0 + kt2 / 2.0 + kt2 * kt2 / 24.0 + kt2 * kt2 * kt2 / 720.0;
        s = t * (1.0 + kt2 / 6.0 + kt2 * kt2 / 120.0 + kt2 * kt2 * kt2 / 5040.0);
    } else if (k < 0.0) {
        const double wd = sqrt(-k);
        c = cos(wd * t);
        s = sin(wd * t) / wd;
    } else {
        const double g = sqrt(k);
        c = cosh(g * t);
        s = sinh(g * t) / g;
    }
    const double E = exp(-zeta * wn * t);
    const double zw = zeta * wn;
    phi[0] = E * (c + s * zw);
    phi[1] = E * s;
    phi[2] = -E * s * wn * wn;
    phi[3] = E * (c - s * zw);
}

static double clamp(double u, double lim)
{
    return u > lim ? lim : (u < -lim ? -lim : u);
}

/* Response to a unit-slope set-point ramp r(t) = t from rest after tau seconds:
   g = x(tau) (s), h = x'(tau) (1).  Closed form g = tau - (2 zeta/wn)(1 - phi0) - phi1,
   h = 1 - phi3 + (2 zeta/wn) phi2 cancels badly for short pieces, so there the Taylor
   series is summed: x^(n)(0) = y_n with y_0..2 = 0, y_3 = wn^2,
   y_n = -wn^2 y_(n-2) - 2 zeta wn y_(n-1). */
static void ramp_response(double wn, double zeta, double tau, const double phi[4], double *g, double *h)
{
    const double rate = (zeta > 0.5 ? 2.0 * zeta : 1.0) * wn; /* growth rate of the y_n */
    if (rate * tau >= 0.5) {
        const double lag = 2.0 * zeta / wn;
        *g = tau - lag * (1.0 - phi[0]) - phi[1];
        *h = 1.0 - phi[3] + lag * phi[2];
        return;
    }
    double y_before = 0.0, y = wn * wn;   /* y_(n-1), y_n for n = 3 */
    double pw = tau * tau / 2.0;           /* tau^(n-1) / (n-1)! */
    double sg = 0.0, sh = 0.0;
    for (int n = 3; n < 60; n++) {
        const double th = y * pw;          /* y_n tau^(n-1) / (n-1)!, a term of h */
        pw *= tau / n;
        const double tg = y * pw;          /* y_n tau^n / n!, a term of g */
        sg += tg;
        sh += th;
        if (fabs(th) <= 1e-18 * fabs(sh) && fabs(tg) <= 1e-18 * fabs(sg)) break;
        const double y_after = -wn * wn * y_before - 2.0 * zeta * wn * y;
        y_before = y;
        y = y_after;
    }
    *g = sg;
    *h = sh;
}

/* Propagate one axis over tau seconds while its set-point moves at slope sr (mm/s,
   0 = constant) from r, by superposition: free response about the set-point at the
   start of the piece plus sr times the unit-ramp response (g, h). */
static void piece(PiezoAxis *a, double sr, double tau, const double phi[4], double g, double h)
{
    const double dx = a->x - a->r;
    const double v = a->v;
    a->x = a->r + phi[0] * dx + phi[1] * v + sr * g;
    a->v = phi[2] * dx + phi[3] * v + sr * h;
    a->r += sr * tau;
}

/* Transition matrix and ramp response over tau: cached for the full internal step. */
static const PiezoPieceCoeffs *coeffs_for(const PiezoModel *m, double tau, int full, PiezoPieceCoeffs *buf)
{
    if (full) return &m->step_coeffs;
    piezo_free_response(m->wn, m->par.zeta, tau, buf->phi);
    ramp_response(m->wn, m->par.zeta, tau, buf->phi, &buf->g, &buf->h);
    return buf;
}

/* Advance one axis by tau seconds towards the clamped set-point u (mm):
   at most a ramp at +-slew up to u and a constant piece after it. */
static void axis_step(const PiezoModel *m, PiezoAxis *a, double u, double tau, int full)
{
    PiezoPieceCoeffs buf;
    const PiezoPieceCoeffs *k;
    double rest = tau;
    const double d = u - a->r;
    if (d != 0.0) {
        const double t_reach = fabs(d) / m->par.slew_mm_s; /* 0 for slew = inf */
        const double sr = copysign(m->par.slew_mm_s, d);
        if (t_reach <= 0.0) {
            a->r = u;
        } else if (t_reach >= rest) { /* ramps for the whole step */
            k = coeffs_for(m, rest, full, &buf);
            piece(a, sr, rest, k->phi, k->g, k->h);
            if (sr > 0.0 ? a->r > u : a->r < u) a->r = u;
            rest = 0.0;
        } else {                      /* reaches u within the step */
            k = coeffs_for(m, t_reach, 0, &buf);
            piece(a, sr, t_reach, k->phi, k->g, k->h);
            a->r = u;
            rest -= t_reach;
            full = 0;
        }
    }
    if (rest > 0.0) {
        k = coeffs_for(m, rest, full, &buf);
        piece(a, 0.0, rest, k->phi, 0.0, 0.0);
    }
    /* hard stops: inelastic */
    const double L = m->par.travel_mm;
    a->at_stop = 0;
    if (a->x > L) { a->x = L; if (a->v > 0.0) a->v = 0.0; a->at_stop = 1; }
    if (a->x < -L) { a->x = -L; if (a->v < 0.0) a->v = 0.0; a->at_stop = 1; }
}

static void internal_step(PiezoModel *m, double tau, int full)
{
    for (int k = 0; k < PZ_N_AXES; k++)
        axis_step(m, &m->ax[k], clamp(m->setpoint[k], m->par.travel_mm), tau, full);
    m->ticks++;
}

void piezo_init(PiezoModel *m)
{
    m->wn = piezo_omega_n_rad_s(&m->par);
    m->q_mm = m->par.encoder_resolution_nm * 1e-6;
    PiezoPieceCoeffs *k = &m->step_coeffs;
    piezo_free_response(m->wn, m->par.zeta, PZ_INTERNAL_STEP, k->phi);
    ramp_response(m->wn, m->par.zeta, PZ_INTERNAL_STEP, k->phi, &k->g, &k->h);
    m->ticks = 0;
    for (int k = 0; k < PZ_N_AXES; k++) {
        PiezoAxis *a = &m->ax[k];
        a->x = a->r = clamp(m->setpoint[k], m->par.travel_mm);
        a->v = 0.0;
        a->at_stop = 0;
    }
}

void piezo_advance(PiezoModel *m, double h)
{
    if (!(h > 0.0)) return;
    const double dt = PZ_INTERNAL_STEP;
    /* whole internal steps, then one shortened step; a remainder below 1e-9 dt is
       rounding of the master's time and is dropped */
    const int64_t n = (int64_t)floor(h / dt + 1e-9);
    double rest = h - (double)n * dt;
    if (rest < 1e-9 * dt) rest = 0.0;
    for (int64_t j = 0; j < n; j++) internal_step(m, dt, 1);
    if (rest > 0.0) internal_step(m, rest, 0);
}

double piezo_position(const PiezoModel *m, int axis)
{
    return m->ax[axis].x;
}

double piezo_encoder(const PiezoModel *m, int axis)
{
    const double x = m->ax[axis].x;
    return m->q_mm > 0.0 ? m->q_mm * floor(x / m->q_mm + 0.5) : x;
}

int piezo_at_limit(const PiezoModel *m, int axis)
{
    return m->ax[axis].at_stop || fabs(m->setpoint[axis]) > m->par.travel_mm;
}
