/*
 * Unit tests of kerb_scr's codec and ray casting (synthetic segments; no TORCS run).
 *
 * Copyright (C) 2026 the kerb authors
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#include <math.h>
#include <stdio.h>
#include <string.h>

#include "scr_proto.h"
#include "scr_sensors.h"

static int failures = 0;
static int checks = 0;

#define CHECK(cond)                                                   \
    do {                                                              \
        checks++;                                                     \
        if (!(cond)) {                                                \
            failures++;                                               \
            fprintf(stderr, "%s:%d: CHECK(%s)\n", __FILE__, __LINE__, #cond); \
        }                                                             \
    } while (0)
#define NEAR(a, b, tol) CHECK(fabs((a) - (b)) <= (tol))

static void set_v(t3Dd &v, double x, double y) {
    v.x = (tdble)x;
    v.y = (tdble)y;
    v.z = 0;
}

/* A straight from (0, 0) heading +x (100 m), then a 90-degree curve of radius 100 (left or
 * right), width 15 m. */
struct Track {
    tTrackSeg str;
    tTrackSeg arc;
};

static void make_track(Track *t, int arc_type) {
    memset(t, 0, sizeof *t);
    const double w = 15.0, r = 100.0;
    tTrackSeg &s = t->str;
    s.type = TR_STR;
    s.width = s.startWidth = s.endWidth = (tdble)w;
    s.length = 100;
    set_v(s.vertex[TR_SL], 0, w / 2);
    set_v(s.vertex[TR_SR], 0, -w / 2);
    set_v(s.vertex[TR_EL], 100, w / 2);
    set_v(s.vertex[TR_ER], 100, -w / 2);
    tTrackSeg &a = t->arc;
    a.type = arc_type;
    a.width = a.startWidth = a.endWidth = (tdble)w;
    a.radius = (tdble)r;
    a.arc = (tdble)(M_PI / 2);
    a.angle[TR_ZS] = 0;
    if (arc_type == TR_LFT) {
        set_v(a.center, 100, r);
        a.radiusl = (tdble)(r - w / 2);
        a.radiusr = (tdble)(r + w / 2);
        set_v(a.vertex[TR_SL], 100, w / 2);
        set_v(a.vertex[TR_SR], 100, -w / 2);
        set_v(a.vertex[TR_EL], 100 + r - w / 2, r);
        set_v(a.vertex[TR_ER], 100 + r + w / 2, r);
    } else {
        set_v(a.center, 100, -r);
        a.radiusl = (tdble)(r + w / 2);
        a.radiusr = (tdble)(r - w / 2);
        set_v(a.vertex[TR_SL], 100, w / 2);
        set_v(a.vertex[TR_SR], 100, -w / 2);
        set_v(a.vertex[TR_EL], 100 + r + w / 2, -r);
        set_v(a.vertex[TR_ER], 100 + r - w / 2, -r);
    }
    s.next = &a;
    a.prev = &s;
    s.prev = NULL;
    a.next = NULL;
}

static void test_rays() {
    Track t;
    make_track(&t, TR_LFT);
    const double tol = 1e-3;
    NEAR(scr::ray_to_edge(&t.str, 50, 0, M_PI / 2, 200), 7.5, tol);   /* left */
    NEAR(scr::ray_to_edge(&t.str, 50, 0, -M_PI / 2, 200), 7.5, tol);  /* right */
    NEAR(scr::ray_to_edge(&t.str, 50, 2, M_PI / 2, 200), 5.5, tol);
    NEAR(scr::ray_to_edge(&t.str, 50, 0, M_PI / 4, 200), 7.5 * sqrt(2.0), tol);
    /* Straight ahead into the left curve: the outer (right) edge of radius 107.5. */
    double ahead = 50 + sqrt(107.5 * 107.5 - 100.0 * 100.0);
    NEAR(scr::ray_to_edge(&t.str, 50, 0, 0, 200), ahead, tol);
    NEAR(scr::ray_to_edge(&t.str, 50, 0, 0, 60), 60, 1e-9); /* capped at max range */
    /* Backwards: the straight has no previous segment here, so the range is the maximum. */
    NEAR(scr::ray_to_edge(&t.str, 50, 0, M_PI, 200), 200, 1e-9);
    /* From inside the curve, on its centreline at 45 degrees, pointing at the centre: the
     * inner edge is 7.5 m away; away from the centre, the outer edge 7.5 m. */
    double px = 100 + 100 * sin(M_PI / 4), py = 100 - 100 * cos(M_PI / 4);
    double to_centre = atan2(100 - py, 100 - px);
    NEAR(scr::ray_to_edge(&t.arc, px, py, to_centre, 200), 7.5, tol);
    NEAR(scr::ray_to_edge(&t.arc, px, py, to_centre + M_PI, 200), 7.5, tol);
    /* Backwards out of the curve into the straight, along the straight's axis: the curve has no
     * edge on that line before its start, and the straight has no previous segment. */
    NEAR(scr::ray_to_edge(&t.arc, 101, 0, M_PI, 200), 200, 1e-9);

    make_track(&t, TR_RGT);
    NEAR(scr::ray_to_edge(&t.str, 50, 0, 0, 200), ahead, tol); /* the outer (left) edge */
    px = 100 + 100 * sin(M_PI / 4);
    py = -100 + 100 * cos(M_PI / 4);
    to_centre = atan2(-100 - py, 100 - px);
    NEAR(scr::ray_to_edge(&t.arc, px, py, to_centre, 200), 7.5, tol);
    NEAR(scr::ray_to_edge(&t.arc, px, py, to_centre + M_PI, 200), 7.5, tol);
}

static void test_sectors() {
    CHECK(scr::opponent_sector(0.0) == 18);
    CHECK(scr::opponent_sector(0.01) == 17);
    CHECK(scr::opponent_sector(-0.01) == 18);
    CHECK(scr::opponent_sector(M_PI) == 0);
    CHECK(scr::opponent_sector(-M_PI + 0.01) == 35);
    CHECK(scr::opponent_sector(3 * M_PI) == 0);
    CHECK(scr::opponent_sector(M_PI / 2) == 9);
}

static void test_actions() {
    scr::Actions a;
    int n = scr::parse_actions(
        "(accel 1.000)(brake 0.000)(gear 2.000)(steer -0.500)(clutch 0.250)(focus 30.000)(meta 0.000)",
        &a);
    CHECK(n == 7);
    NEAR(a.accel, 1.0, 1e-12);
    NEAR(a.brake, 0.0, 1e-12);
    CHECK(a.gear == 2);
    NEAR(a.steer, -0.5, 1e-12);
    NEAR(a.clutch, 0.25, 1e-12);
    NEAR(a.focus, 30.0, 1e-12);
    CHECK(a.meta == 0);
    n = scr::parse_actions("(steer 0.2)", &a);
    CHECK(n == 1);
    CHECK(a.gear == 1 && a.accel == 0 && a.meta == 0 && a.focus == 0);
    n = scr::parse_actions("(accel 3)(brake -1)(gear 9)(steer -7)(meta 1.000)", &a);
    CHECK(n == 5);
    CHECK(a.accel == 1 && a.brake == 0 && a.gear == 6 && a.steer == -1 && a.meta == 1);
    n = scr::parse_actions("(gear -1.000)(steering 1)", &a); /* "steering" is no SCR tag */
    CHECK(n == 1 && a.gear == -1 && a.steer == 0);
    CHECK(scr::parse_actions("***identified***", &a) == 0);
}

/* As TORCS's scr_server: meta restarts only when it equals 1; focus reads the first value. */
static void test_like_torcs() {
    scr::Actions a;
    const char *restart[] = {"(meta 1)", "(meta 1.000)", "(meta 1.0000000)", "(meta 1e0)"};
    for (const char *m : restart) {
        CHECK(scr::parse_actions(m, &a) == 1);
        CHECK(a.meta == 1);
    }
    const char *no_restart[] = {"(meta 0.500)", "(meta 0.700)", "(meta 0.999)", "(meta 1.001)",
                                "(meta 2.000)", "(meta -1)", "(meta 0.000)"};
    for (const char *m : no_restart) {
        CHECK(scr::parse_actions(m, &a) == 1);
        CHECK(a.meta == 0);
    }
    CHECK(scr::parse_actions("(accel 0.5)(focus -90 -45 0 45 90)(meta 0)", &a) == 3);
    NEAR(a.focus, -90.0, 1e-12);
    NEAR(a.accel, 0.5, 1e-12);
    CHECK(a.meta == 0);
}

/* A car at rest: tiny magnitudes and -0 are written as 0. */
static void test_writer_flushes_tiny_values() {
    char buf[256];
    scr::Writer w(buf, sizeof buf);
    double v[5] = {7.39e-176, -2.5e-310, -0.0, 9.9e-13, 1.5e-5};
    w.add("speedX", v, 5);
    CHECK(w.ok());
    CHECK(strcmp(buf, "(speedX 0 0 0 0 1.5e-05)") == 0);
}

static void test_init() {
    double ang[scr::N_TRACK];
    CHECK(scr::parse_init(
        "SCR(init -45 -19 -12 -7 -4 -2.5 -1.7 -1 -.5 0 .5 1 1.7 2.5 4 7 12 19 45)", "SCR", ang));
    NEAR(ang[0], -45, 1e-12);
    NEAR(ang[8], -0.5, 1e-12);
    NEAR(ang[18], 45, 1e-12);
    CHECK(scr::parse_init("SCR(init)", "SCR", ang));
    NEAR(ang[0], -90, 1e-12);
    NEAR(ang[9], 0, 1e-12);
    NEAR(ang[18], 90, 1e-12);
    CHECK(scr::parse_init("SCR(init 1 2 3)", "SCR", ang)); /* malformed: the fallback */
    NEAR(ang[1], -80, 1e-12);
    CHECK(!scr::parse_init("BOT(init)", "SCR", ang));
    CHECK(scr::parse_init("BOT(init)", "", ang));
    CHECK(!scr::parse_init("(accel 1)", "", ang));
}

static void test_writer() {
    char buf[scr::MAX_MSG];
    scr::Writer w(buf, sizeof buf);
    double opp[36], track[19], focus[5], spin[4];
    for (int i = 0; i < 36; i++) opp[i] = 123.456789;
    for (int i = 0; i < 19; i++) track[i] = 199.999999;
    for (int i = 0; i < 5; i++) focus[i] = 188.888888;
    for (int i = 0; i < 4; i++) spin[i] = -123.456789;
    w.add("angle", -3.14159265);
    w.add("curLapTime", 1234.56789);
    w.add("damage", 12345);
    w.add("distFromStart", 12345.6789);
    w.add("distRaced", 123456.789);
    w.add("fuel", 59.9999);
    w.add_int("gear", -1);
    w.add("lastLapTime", 1234.56789);
    w.add("opponents", opp, 36);
    w.add_int("racePos", 10);
    w.add("rpm", 10000.1234);
    w.add("speedX", -123.456789);
    w.add("speedY", -123.456789);
    w.add("speedZ", -123.456789);
    w.add("track", track, 19);
    w.add("trackPos", -1.23456789);
    w.add("wheelSpinVel", spin, 4);
    w.add("z", 0.3456789);
    w.add("focus", focus, 5);
    CHECK(w.ok());
    CHECK(w.length() + 1 <= scr::MAX_MSG);
    CHECK(strncmp(buf, "(angle -3.14159)(curLapTime 1234.57)", 36) == 0);
    CHECK(strstr(buf, "(gear -1)(lastLapTime") != NULL);
    char tiny[8];
    scr::Writer t(tiny, sizeof tiny);
    t.add("angle", 1.0);
    t.add("curLapTime", 1.0);
    CHECK(!t.ok());
    char msg[] = "***identified***\0\0 \n";
    size_t len = sizeof msg - 1;
    scr::strip(msg, &len);
    CHECK(len == 16 && strcmp(msg, "***identified***") == 0);
}

int main() {
    test_rays();
    test_sectors();
    test_actions();
    test_like_torcs();
    test_writer_flushes_tiny_values();
    test_init();
    test_writer();
    printf("%d passed, %d failed\n", checks - failures, failures);
    return failures ? 1 : 0;
}
