/*
 * kerb_scr: SCR sensor geometry on TORCS's track segments.
 *
 * Copyright (C) 2026 the kerb authors
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#include "scr_sensors.h"

#include <math.h>

namespace scr {

static const double TWO_PI = 6.283185307179586;
static const double T_EPS = 1e-6;     /* [m] a ray that just crossed a line may not re-cross it */
static const double U_SLACK = 1e-6;   /* relative slack on a boundary line's extent */
static const double ARC_SLACK = 1e-7; /* [rad] slack on a curve's angular extent */
static const int MAX_SEGMENTS = 4096; /* guard on the segments one ray walks */

/* Ray P + t D (|D| = 1) against the line piece A -> B: t > tmin with the hit inside the piece. */
static bool hit_line(double px, double py, double dx, double dy, const t3Dd &a, const t3Dd &b,
                     double tmin, double *t) {
    double ex = b.x - a.x, ey = b.y - a.y;
    double den = dx * ey - dy * ex;
    if (fabs(den) < 1e-12) return false;
    double wx = a.x - px, wy = a.y - py;
    double tt = (wx * ey - wy * ex) / den;
    double uu = (wx * dy - wy * dx) / den;
    if (tt <= tmin || uu < -U_SLACK || uu > 1.0 + U_SLACK) return false;
    *t = tt;
    return true;
}

/* True when the point (qx, qy) relative to the curve's centre lies within the curve's arc. */
static bool in_arc(const tTrackSeg *s, double qx, double qy) {
    double delta;
    if (s->type == TR_LFT) {
        delta = atan2(qx, -qy) - s->angle[TR_ZS];
    } else {
        delta = s->angle[TR_ZS] - atan2(-qx, qy);
    }
    delta = fmod(delta, TWO_PI);
    if (delta < 0) delta += TWO_PI;
    return delta <= s->arc + ARC_SLACK || delta >= TWO_PI - ARC_SLACK;
}

/* Ray against the circle of radius r around the curve's centre, within the curve's arc. */
static bool hit_circle(const tTrackSeg *s, double r, double px, double py, double dx, double dy,
                       double tmin, double *t) {
    double cx = px - s->center.x, cy = py - s->center.y;
    double b = dx * cx + dy * cy;
    double c = cx * cx + cy * cy - r * r;
    double disc = b * b - c;
    if (disc < 0) return false;
    double sq = sqrt(disc);
    double roots[2] = {-b - sq, -b + sq};
    for (int i = 0; i < 2; i++) {
        double tt = roots[i];
        if (tt <= tmin) continue;
        if (in_arc(s, cx + tt * dx, cy + tt * dy)) {
            *t = tt;
            return true;
        }
    }
    return false;
}

double ray_to_edge(const tTrackSeg *seg, double x, double y, double heading, double max_range) {
    const double dx = cos(heading), dy = sin(heading);
    double tmin = 0.0;
    const tTrackSeg *s = seg;
    for (int guard = 0; s != NULL && guard < MAX_SEGMENTS; guard++) {
        enum { NONE, EDGE, END, START } kind = NONE;
        double best = HUGE_VAL, t;
        if (s->type == TR_STR) {
            if (hit_line(x, y, dx, dy, s->vertex[TR_SL], s->vertex[TR_EL], tmin, &t) && t < best) {
                best = t;
                kind = EDGE;
            }
            if (hit_line(x, y, dx, dy, s->vertex[TR_SR], s->vertex[TR_ER], tmin, &t) && t < best) {
                best = t;
                kind = EDGE;
            }
        } else {
            if (hit_circle(s, s->radiusl, x, y, dx, dy, tmin, &t) && t < best) {
                best = t;
                kind = EDGE;
            }
            if (hit_circle(s, s->radiusr, x, y, dx, dy, tmin, &t) && t < best) {
                best = t;
                kind = EDGE;
            }
        }
        if (hit_line(x, y, dx, dy, s->vertex[TR_EL], s->vertex[TR_ER], tmin, &t) && t < best) {
            best = t;
            kind = END;
        }
        if (hit_line(x, y, dx, dy, s->vertex[TR_SL], s->vertex[TR_SR], tmin, &t) && t < best) {
            best = t;
            kind = START;
        }
        if (kind == NONE || best >= max_range) return max_range;
        if (kind == EDGE) return best;
        tmin = best + T_EPS;
        s = (kind == END) ? s->next : s->prev;
    }
    return max_range;
}

int opponent_sector(double bearing) {
    int k = (int)floor((M_PI - bearing) * (36.0 / TWO_PI) + 1e-9);
    k %= 36;
    if (k < 0) k += 36;
    return k;
}

}  // namespace scr
