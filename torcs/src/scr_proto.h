/*
 * kerb_scr: the SCR protocol's text codec (no TORCS dependency).
 *
 * Copyright (C) 2026 the kerb authors
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#ifndef KERB_SCR_PROTO_H
#define KERB_SCR_PROTO_H

#include <stddef.h>

namespace scr {

const int N_TRACK = 19;      /* track rangefinders */
const int N_FOCUS = 5;       /* focus rangefinders */
const int N_OPPONENTS = 36;  /* 10-degree opponent sectors */
const size_t MAX_MSG = 1000; /* one datagram, NUL included */
/* Sensor magnitudes below this are written as 0 (and -0 as 0): float round-off, not readings. */
const double ZERO_BELOW = 1e-12;

/* The client's actions. parse_actions() resets every field to its default first. */
struct Actions {
    double accel;   /* [0, 1], default 0 */
    double brake;   /* [0, 1], default 0 */
    int gear;       /* -1..6, default 1 */
    double steer;   /* [-1, 1], +1 full left, default 0 */
    double clutch;  /* [0, 1], default 0 */
    double focus;   /* [deg], default 0; outside [-90, 90]: no focus reading */
    int meta;       /* 1: restart the race (only for a value equal to 1, as TORCS), default 0 */
};

void default_actions(Actions *a);

/* Parses "(accel a)(brake b)(gear g)(steer s)(clutch c)(focus f)(meta m)" in any order.
 * Numbers may be floats where an integer is meant ("(gear 1.000)"). A group with several values
 * takes the first, as TORCS's parser ("(focus -90 -45 0 45 90)": -90). meta is 1 only for a
 * value equal to 1 ("1", "1.000"), as TORCS restarts only on meta == 1. Missing fields keep
 * their defaults; values are clamped to their ranges. Returns the number of known fields found. */
int parse_actions(const char *msg, Actions *a);

/* True when msg is an identification "<id>(init a1 ... a19)". id may be empty (any id).
 * Fills angles_deg[19] with the requested rangefinder angles, or with SCR's fallback
 * -90, -80, ..., 90 when they are missing or malformed. */
bool parse_init(const char *msg, const char *id, double angles_deg[N_TRACK]);

/* The fallback rangefinder angles: -90 .. 90 in steps of 10 degrees. */
void default_angles(double angles_deg[N_TRACK]);

/* Appends "(name v1 v2 ...)" groups to a fixed buffer; numbers are written with %.6g, magnitudes
 * below ZERO_BELOW (and non-finite values) as 0. */
class Writer {
public:
    Writer(char *buf, size_t cap);
    void add(const char *name, double v);
    void add(const char *name, const double *v, int n);
    void add_int(const char *name, int v);
    /* Length of the text written (without the NUL); ok() is false if it was truncated. */
    size_t length() const { return len_; }
    bool ok() const { return ok_; }

private:
    void put(const char *fmt, double v);
    void raw(const char *s);
    char *buf_;
    size_t cap_;
    size_t len_;
    bool ok_;
};

/* Strips trailing NULs, whitespace, in place. Returns msg. */
char *strip(char *msg, size_t *len);

}  // namespace scr

#endif
