/*
 * kerb_scr: the SCR protocol's text codec.
 *
 * Copyright (C) 2026 the kerb authors
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#include "scr_proto.h"

#include <ctype.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

namespace scr {

static double clampd(double v, double lo, double hi) {
    if (!(v == v)) return lo; /* NaN */
    return v < lo ? lo : (v > hi ? hi : v);
}

void default_actions(Actions *a) {
    a->accel = 0.0;
    a->brake = 0.0;
    a->gear = 1;
    a->steer = 0.0;
    a->clutch = 0.0;
    a->focus = 0.0;
    a->meta = 0;
}

int parse_actions(const char *msg, Actions *a) {
    default_actions(a);
    int found = 0;
    const char *p = msg;
    while ((p = strchr(p, '(')) != NULL) {
        p++;
        while (*p == ' ') p++;
        const char *name = p;
        while (*p && *p != ' ' && *p != ')' && *p != '(') p++;
        size_t n = (size_t)(p - name);
        if (*p != ' ') continue;
        char *end = NULL;
        double v = strtod(p, &end);
        if (end == p) continue;
        p = end;
#define IS(lit) (n == sizeof(lit) - 1 && strncmp(name, lit, n) == 0)
        if (IS("accel")) {
            a->accel = clampd(v, 0.0, 1.0);
        } else if (IS("brake")) {
            a->brake = clampd(v, 0.0, 1.0);
        } else if (IS("gear")) {
            a->gear = (int)lround(clampd(v, -1.0, 6.0));
        } else if (IS("steer")) {
            a->steer = clampd(v, -1.0, 1.0);
        } else if (IS("clutch")) {
            a->clutch = clampd(v, 0.0, 1.0);
        } else if (IS("focus")) {
            a->focus = (v == v) ? v : 360.0;
        } else if (IS("meta")) {
            a->meta = (v == 1.0) ? 1 : 0; /* TORCS restarts on meta == 1 only */
        } else {
            continue;
        }
#undef IS
        found++;
    }
    return found;
}

void default_angles(double angles_deg[N_TRACK]) {
    for (int i = 0; i < N_TRACK; i++) angles_deg[i] = -90.0 + 10.0 * i;
}

bool parse_init(const char *msg, const char *id, double angles_deg[N_TRACK]) {
    size_t idlen = id ? strlen(id) : 0;
    if (idlen && strncmp(msg, id, idlen) != 0) return false;
    const char *p = strstr(msg + idlen, "(init");
    if (!p) return false;
    p += 5;
    double tmp[N_TRACK];
    int n = 0;
    while (n < N_TRACK) {
        char *end = NULL;
        double v = strtod(p, &end);
        if (end == p || !isfinite(v)) break;
        tmp[n++] = v;
        p = end;
    }
    if (n == N_TRACK) {
        for (int i = 0; i < N_TRACK; i++) angles_deg[i] = tmp[i];
    } else {
        default_angles(angles_deg);
    }
    return true;
}

Writer::Writer(char *buf, size_t cap) : buf_(buf), cap_(cap), len_(0), ok_(cap > 0) {
    if (cap) buf_[0] = '\0';
}

void Writer::raw(const char *s) {
    size_t n = strlen(s);
    if (len_ + n + 1 > cap_) {
        ok_ = false;
        return;
    }
    memcpy(buf_ + len_, s, n + 1);
    len_ += n;
}

void Writer::put(const char *fmt, double v) {
    char tmp[64];
    if (!isfinite(v) || fabs(v) < ZERO_BELOW) v = 0.0; /* also -0 */
    snprintf(tmp, sizeof tmp, fmt, v);
    raw(tmp);
}

void Writer::add(const char *name, double v) { add(name, &v, 1); }

void Writer::add(const char *name, const double *v, int n) {
    raw("(");
    raw(name);
    for (int i = 0; i < n; i++) put(" %.6g", v[i]);
    raw(")");
}

void Writer::add_int(const char *name, int v) {
    char tmp[64];
    snprintf(tmp, sizeof tmp, "(%s %d)", name, v);
    raw(tmp);
}

char *strip(char *msg, size_t *len) {
    size_t n = *len;
    while (n > 0 && (msg[n - 1] == '\0' || isspace((unsigned char)msg[n - 1]))) n--;
    msg[n] = '\0';
    *len = n;
    return msg;
}

}  // namespace scr
