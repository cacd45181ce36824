/*
 * kerb_scr: a TORCS 1.3.x robot module that hands its cars to SCR clients over UDP.
 *
 * Car i (robot index i, 0..9) listens on UDP HOST:PORT+i. At each race start it blocks until a
 * client identifies ("<id>(init a1 .. a19)" -> "***identified***"); then at every robot call
 * (every 0.02 s of simulated time) it sends the SCR sensors, waits for the client's actions and
 * applies them. "(meta 1)" (exactly 1, as TORCS's scr_server) ends the race ("***restart***", or
 * "***shutdown***" when the race file holds no further race); the end of the race for any other
 * reason sends "***shutdown***" and quits TORCS. As in TORCS, identification happens before the
 * race: during it, datagrams from any address other than the car's client are dropped (they
 * neither identify nor drive). Settings come from the environment (see torcs/README.md):
 *   KERB_SCR_HOST (127.0.0.1), KERB_SCR_PORT (3001), KERB_SCR_ID ("SCR", empty: any id),
 *   KERB_SCR_TIMEOUT_MS (-1: wait for every answer; N >= 0: reuse the last actions after N ms),
 *   KERB_SCR_RACES (races in the race file, 1), KERB_SCR_IDLE_EXIT_S (0: never; N: quit TORCS
 *   after N s without a client datagram), KERB_SCR_STALL_WARN_S (5: say on stderr, at most once
 *   per N s, that a car has had no usable answer for N s; 0: never), KERB_SCR_VERBOSE (0),
 *   KERB_SCR_DIE_WITH_PARENT (0; 1: TORCS is killed when its launcher dies, see die_with_launcher),
 *   KERB_SCR_CARLOG (empty: off; a path: one JSON line per lap any car of the race completes, and
 *   one per car when the race ends or a client ends it, see log_cars: how kerb times TORCS's
 *   own robots).
 *
 * The module is linked with -z nodelete: TORCS unloads robot modules after every race, and
 * keeping this one resident keeps its sockets (and datagrams queued in them) across restarts.
 *
 * Copyright (C) 2026 the kerb authors
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <signal.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

#include <car.h>
#include <raceman.h>
#include <robot.h>
#include <robottools.h>
#include <tgf.h>
#include <track.h>

#include "scr_proto.h"
#include "scr_sensors.h"

namespace {

const int NBBOTS = 10;
const double MAX_RANGE = 200.0;      /* [m] track, focus and opponents sensors */
const double FOCUS_COOLDOWN = 1.0;   /* [s] between two focus readings */
const double RAD_TO_RPM = 60.0 / (2.0 * M_PI);
const double MS_TO_KMH = 3.6;

struct Config {
    char host[64];
    int port;
    char id[64];
    int timeout_ms;     /* < 0: wait for the answer */
    int races;          /* races in the race file */
    double idle_exit_s; /* <= 0: never */
    double stall_warn_s; /* <= 0: never */
    int verbose;
    char carlog[1024];  /* empty: no car log */
};

struct Bot {
    int sock;
    bool identified;
    sockaddr_in client;
    double angles_deg[scr::N_TRACK];
    scr::Actions act;      /* the actions in force */
    double focus_next;     /* [s] simulated time of the next allowed focus reading */
    double dist_raced;     /* [m] accumulated along the track since the race start */
    double prev_from_start;
    bool have_prev;
    bool done;             /* restart or shutdown sent: no more talk this race */
    tTrack *track;
    long steps;
    long timeouts;
    double last_rx;        /* monotonic time of the last datagram (or of the socket's opening) */
    double last_usable;    /* monotonic time of the last used answer or identification */
    double warned_at;      /* monotonic time of the last stall warning */
    long rejected;         /* datagrams of the client that hold no action, this race */
    long foreign;          /* datagrams from other addresses dropped, this race */
    long rejected_since;   /* ... since the last used answer */
    long foreign_since;
    bool foreign_said;     /* the first foreign datagram of the race was reported */
};

Config g_cfg;
bool g_cfg_loaded = false;
Bot g_bots[NBBOTS];
bool g_bots_init = false;
int g_race_no = 0;              /* races started since TORCS started */
bool g_race_active = false;
bool g_restart_requested = false;

/* The car log (KERB_SCR_CARLOG): every car of the race, robots included, as TORCS sees it. */
const int MAX_LOGGED_CARS = 64;
struct LoggedCar {
    int laps;           /* TORCS's lap counter when last seen */
    long off_steps;     /* robot steps (0.02 s) with the car's centre beyond the road's edge */
};
LoggedCar g_logged[MAX_LOGGED_CARS];
double g_logged_time = -1e30; /* simulated time of the last step logged */
int g_logged_race = -1;       /* the race the log's state belongs to */
bool g_logged_end = false;    /* this race's end lines were written */

/* KERB_SCR_DIE_WITH_PARENT=1 (kerb's HeadlessRace sets it; TORCS launched by hand is left
 * alone): SIGKILL this process when its parent (the launcher script, which itself dies with kerb)
 * dies, whatever killed it, so that no TORCS outlives kerb. kerb starts the launcher as the
 * leader of a new session and process group; the launcher forks torcs-bin into them. A
 * launcher that died before this call (the window between its fork and this module's loading)
 * has handed torcs-bin to init or a subreaper, outside that session: quit at once. A launcher
 * that exec'd torcs-bin made it the leader, whose parent is kerb itself: the death signal the
 * launcher asked for before its exec stays in force. */
void die_with_launcher() {
    if (prctl(PR_SET_PDEATHSIG, SIGKILL, 0, 0, 0) != 0) {
        fprintf(stderr, "kerb_scr: prctl(PR_SET_PDEATHSIG): %s\n", strerror(errno));
        return;
    }
    if (getpid() == getpgrp()) return; /* the launcher exec'd torcs-bin */
    pid_t parent = getppid();
    if (parent <= 1 || getsid(parent) != getsid(0)) {
        fprintf(stderr, "kerb_scr: TORCS's launcher (and so kerb) died before the bridge loaded: quitting\n");
        fflush(stderr);
        _exit(1);
    }
}

void load_config() {
    if (g_cfg_loaded) return;
    g_cfg_loaded = true;
    const char *v;
    if ((v = getenv("KERB_SCR_DIE_WITH_PARENT")) && atoi(v) != 0) die_with_launcher();
    snprintf(g_cfg.host, sizeof g_cfg.host, "%s", (v = getenv("KERB_SCR_HOST")) && *v ? v : "127.0.0.1");
    g_cfg.port = (v = getenv("KERB_SCR_PORT")) && *v ? atoi(v) : 3001;
    v = getenv("KERB_SCR_ID");
    snprintf(g_cfg.id, sizeof g_cfg.id, "%s", v ? v : "SCR");
    g_cfg.timeout_ms = (v = getenv("KERB_SCR_TIMEOUT_MS")) && *v ? atoi(v) : -1;
    g_cfg.races = (v = getenv("KERB_SCR_RACES")) && *v ? atoi(v) : 1;
    if (g_cfg.races < 1) g_cfg.races = 1;
    g_cfg.idle_exit_s = (v = getenv("KERB_SCR_IDLE_EXIT_S")) && *v ? atof(v) : 0.0;
    g_cfg.stall_warn_s = (v = getenv("KERB_SCR_STALL_WARN_S")) && *v ? atof(v) : 5.0;
    g_cfg.verbose = (v = getenv("KERB_SCR_VERBOSE")) && *v ? atoi(v) : 0;
    snprintf(g_cfg.carlog, sizeof g_cfg.carlog, "%s", (v = getenv("KERB_SCR_CARLOG")) ? v : "");
}

/* Copies src into dst (cap bytes) with anything but letters, digits, space and -_. replaced,
 * so that it can be written between JSON quotes as it is. */
void sanitise(char *dst, size_t cap, const char *src) {
    size_t n = 0;
    for (const char *p = src; *p && n + 1 < cap; p++) {
        char ch = *p;
        bool ok = (ch >= 'a' && ch <= 'z') || (ch >= 'A' && ch <= 'Z') || (ch >= '0' && ch <= '9') ||
                  ch == ' ' || ch == '-' || ch == '_' || ch == '.';
        dst[n++] = ok ? ch : '_';
    }
    dst[n] = 0;
}

/* One JSON line of a car: what TORCS's race state says of it. */
void write_car_line(FILE *f, const char *event, double t, tCarElt *c, const LoggedCar &l) {
    char name[64], module[64];
    sanitise(name, sizeof name, c->_name);
    sanitise(module, sizeof module, c->_modName);
    fprintf(f,
            "{\"event\": \"%s\", \"race\": %d, \"time_s\": %.3f, \"car\": %d, \"driver\": \"%s\", "
            "\"module\": \"%s\", \"laps\": %d, \"last_lap_s\": %.3f, \"best_lap_s\": %.3f, "
            "\"damage\": %d, \"position\": %d, \"off_track_s\": %.2f}\n",
            event, g_race_no, t, c->index, name, module, c->_laps > 0 ? c->_laps - 1 : 0,
            c->_lastLapTime, c->_bestLapTime, c->_dammage, c->_pos, l.off_steps * RCM_MAX_DT_ROBOTS);
}

tSituation *g_logged_situation = NULL; /* the race's situation, for the end lines at shutdown */

/* Called at every robot step of the bridge's cars: once per simulated step, a line per lap
 * completed by any car ("lap": TORCS's lap counter rose past 1; laps counts laps done) and
 * the off-road time of every car (its centre beyond the road's edge, counted from the start);
 * with end, a final line per car ("end"), once per race. The file is opened only to write. */
void log_cars(tSituation *s, bool end) {
    if (!g_cfg.carlog[0] || s == NULL) return;
    if (g_logged_race != g_race_no) {
        memset(g_logged, 0, sizeof g_logged);
        g_logged_race = g_race_no;
        g_logged_time = -1e30;
        g_logged_end = false;
    }
    if (end ? g_logged_end : s->currentTime <= g_logged_time) return;
    g_logged_situation = s;
    FILE *f = NULL;
    for (int i = 0; i < s->_ncars; i++) {
        tCarElt *c = s->cars[i];
        if (c->index < 0 || c->index >= MAX_LOGGED_CARS) continue;
        LoggedCar &l = g_logged[c->index];
        bool lap = false;
        if (!end) {
            if (s->currentTime >= 0.0 && c->_trkPos.seg &&
                fabs(c->_trkPos.toMiddle) > c->_trkPos.seg->width / 2.0)
                l.off_steps++;
            lap = c->_laps > l.laps && c->_laps > 1;
            if (c->_laps > l.laps) l.laps = c->_laps;
        }
        if (!end && !lap) continue;
        if (f == NULL && (f = fopen(g_cfg.carlog, "a")) == NULL) {
            fprintf(stderr, "kerb_scr: cannot append to KERB_SCR_CARLOG %s: %s\n", g_cfg.carlog,
                    strerror(errno));
            g_cfg.carlog[0] = 0;
            return;
        }
        write_car_line(f, end ? "end" : "lap", s->currentTime, c, l);
    }
    if (end) g_logged_end = true;
    g_logged_time = s->currentTime;
    if (f != NULL) fclose(f);
}

void init_bots() {
    if (g_bots_init) return;
    g_bots_init = true;
    for (int i = 0; i < NBBOTS; i++) {
        memset(&g_bots[i], 0, sizeof(Bot));
        g_bots[i].sock = -1;
        scr::default_angles(g_bots[i].angles_deg);
        scr::default_actions(&g_bots[i].act);
    }
}

double now_s() {
    timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

void open_socket(int index) {
    Bot &b = g_bots[index];
    if (b.sock >= 0) return;
    int fd = socket(AF_INET, SOCK_DGRAM | SOCK_CLOEXEC, 0);
    if (fd < 0) {
        fprintf(stderr, "kerb_scr: socket: %s\n", strerror(errno));
        exit(1);
    }
    int one = 1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    sockaddr_in addr;
    memset(&addr, 0, sizeof addr);
    addr.sin_family = AF_INET;
    addr.sin_port = htons((unsigned short)(g_cfg.port + index));
    if (inet_pton(AF_INET, g_cfg.host, &addr.sin_addr) != 1) {
        fprintf(stderr, "kerb_scr: KERB_SCR_HOST %s is not an IPv4 address\n", g_cfg.host);
        exit(1);
    }
    if (bind(fd, (sockaddr *)&addr, sizeof addr) < 0) {
        fprintf(stderr, "kerb_scr: cannot bind UDP %s:%d: %s\n", g_cfg.host, g_cfg.port + index,
                strerror(errno));
        exit(1);
    }
    b.sock = fd;
    b.last_rx = now_s();
    printf("kerb_scr: car %d listening on UDP %s:%d\n", index, g_cfg.host, g_cfg.port + index);
    fflush(stdout);
}

void send_text(Bot &b, const char *text) {
    sendto(b.sock, text, strlen(text) + 1, 0, (sockaddr *)&b.client, sizeof b.client);
}

/* Waits up to timeout_ms (< 0: without limit) for a datagram; quits TORCS when the client has
 * been silent for KERB_SCR_IDLE_EXIT_S (counted from its last datagram, across steps).
 * Returns its length (text stripped and NUL-terminated) and its sender, 0 on timeout. */
int receive(Bot &b, char *buf, size_t cap, int timeout_ms, sockaddr_in *sender) {
    double start = now_s();
    for (;;) {
        int wait_ms = timeout_ms;
        if (g_cfg.idle_exit_s > 0) {
            double left = g_cfg.idle_exit_s - (now_s() - b.last_rx);
            if (left <= 0) {
                fprintf(stderr, "kerb_scr: no client datagram for %.0f s (KERB_SCR_IDLE_EXIT_S), quitting TORCS\n",
                        g_cfg.idle_exit_s);
                fflush(stderr);
                exit(3);
            }
            int left_ms = (int)ceil(left * 1000.0);
            if (wait_ms < 0 || left_ms < wait_ms) wait_ms = left_ms;
        }
        pollfd p = {b.sock, POLLIN, 0};
        int r = poll(&p, 1, wait_ms);
        if (r < 0) {
            if (errno == EINTR) continue;
            fprintf(stderr, "kerb_scr: poll: %s\n", strerror(errno));
            return 0;
        }
        if (r == 0) {
            if (timeout_ms >= 0 && (now_s() - start) * 1000.0 >= timeout_ms - 0.5) return 0;
            continue; /* the idle check above decides */
        }
        sockaddr_in from;
        socklen_t fromlen = sizeof from;
        ssize_t n = recvfrom(b.sock, buf, cap - 1, 0, (sockaddr *)&from, &fromlen);
        if (n < 0) {
            if (errno == EINTR || errno == EAGAIN) continue;
            fprintf(stderr, "kerb_scr: recvfrom: %s\n", strerror(errno));
            return 0;
        }
        b.last_rx = now_s();
        buf[n] = '\0';
        size_t len = (size_t)n;
        scr::strip(buf, &len);
        if (len == 0) continue;
        *sender = from;
        return (int)len;
    }
}

bool same_peer(const sockaddr_in &a, const sockaddr_in &b) {
    return a.sin_addr.s_addr == b.sin_addr.s_addr && a.sin_port == b.sin_port;
}

const char *peer_text(const sockaddr_in &a, char *buf, size_t cap) {
    char ip[INET_ADDRSTRLEN] = "?";
    inet_ntop(AF_INET, &a.sin_addr, ip, sizeof ip);
    snprintf(buf, cap, "%s:%d", ip, ntohs(a.sin_port));
    return buf;
}

/* The client answered (or identified): the stall clock starts again. */
void usable(Bot &b) {
    b.last_usable = now_s();
    b.rejected_since = 0;
    b.foreign_since = 0;
}

/* Handles an identification message: replies ***identified***. */
bool try_identify(Bot &b, int index, const char *msg, const sockaddr_in &from) {
    if (!scr::parse_init(msg, g_cfg.id, b.angles_deg)) return false;
    b.client = from;
    b.identified = true;
    usable(b);
    send_text(b, "***identified***");
    if (g_cfg.verbose) {
        fprintf(stderr, "kerb_scr: car %d identified a client (race %d)\n", index, g_race_no);
    }
    return true;
}

void wait_identified(int index) {
    Bot &b = g_bots[index];
    char buf[scr::MAX_MSG + 1];
    printf("kerb_scr: car %d waiting for a client on UDP %s:%d (race %d)\n", index, g_cfg.host,
           g_cfg.port + index, g_race_no);
    fflush(stdout);
    while (!b.identified) {
        sockaddr_in from;
        if (receive(b, buf, sizeof buf, -1, &from) <= 0) continue;
        try_identify(b, index, buf, from); /* anything else (stale actions) is dropped */
    }
}

void compute_sensors(Bot &b, tCarElt *car, tSituation *s, char *out, size_t cap) {
    tTrkLocPos &pos = car->_trkPos;
    tTrackSeg *seg = pos.seg;
    double half_width = seg->width / 2.0;
    double track_pos = half_width > 0 ? pos.toMiddle / half_width : 0.0;

    double angle = RtTrackSideTgAngleL(&pos) - car->_yaw;
    angle = remainder(angle, 2.0 * M_PI);

    double from_start = car->_distFromStartLine;
    if (b.have_prev && b.track) {
        double d = from_start - b.prev_from_start;
        double len = b.track->length;
        if (d > len / 2) d -= len;
        if (d < -len / 2) d += len;
        b.dist_raced += d;
    }
    b.prev_from_start = from_start;
    b.have_prev = true;

    double opponents[scr::N_OPPONENTS];
    for (int k = 0; k < scr::N_OPPONENTS; k++) opponents[k] = MAX_RANGE;
    const int gone = RM_CAR_STATE_DNF | RM_CAR_STATE_PULLUP | RM_CAR_STATE_PULLSIDE | RM_CAR_STATE_PULLDN;
    for (int i = 0; i < s->_ncars; i++) {
        tCarElt *o = s->cars[i];
        if (o == car || (o->_state & gone)) continue;
        double dx = o->_pos_X - car->_pos_X, dy = o->_pos_Y - car->_pos_Y;
        double d = sqrt(dx * dx + dy * dy);
        if (d >= MAX_RANGE) continue;
        int k = scr::opponent_sector(atan2(dy, dx) - car->_yaw);
        if (d < opponents[k]) opponents[k] = d;
    }

    bool on_track = fabs(track_pos) <= 1.0;
    double track[scr::N_TRACK];
    for (int j = 0; j < scr::N_TRACK; j++) {
        track[j] = on_track ? scr::ray_to_edge(seg, car->_pos_X, car->_pos_Y,
                                               car->_yaw - b.angles_deg[j] * M_PI / 180.0, MAX_RANGE)
                            : -1.0;
    }

    double focus[scr::N_FOCUS];
    double f = b.act.focus;
    if (on_track && f >= -90.0 && f <= 90.0 && s->currentTime >= b.focus_next - 1e-9) {
        for (int j = 0; j < scr::N_FOCUS; j++) {
            double a = f + (j - scr::N_FOCUS / 2);
            focus[j] = scr::ray_to_edge(seg, car->_pos_X, car->_pos_Y, car->_yaw - a * M_PI / 180.0,
                                        MAX_RANGE);
        }
        b.focus_next = s->currentTime + FOCUS_COOLDOWN;
    } else {
        for (int j = 0; j < scr::N_FOCUS; j++) focus[j] = -1.0;
    }

    /* SCR's order: front-left, front-right, rear-left, rear-right. */
    double spin[4] = {car->_wheelSpinVel(FRNT_LFT), car->_wheelSpinVel(FRNT_RGT),
                      car->_wheelSpinVel(REAR_LFT), car->_wheelSpinVel(REAR_RGT)};

    scr::Writer w(out, cap);
    w.add("angle", angle);
    w.add("curLapTime", car->_curLapTime);
    w.add("damage", car->_dammage);
    w.add("distFromStart", from_start);
    w.add("distRaced", b.dist_raced);
    w.add("fuel", car->_fuel);
    w.add_int("gear", car->_gear);
    w.add("lastLapTime", car->_lastLapTime);
    w.add("opponents", opponents, scr::N_OPPONENTS);
    w.add_int("racePos", car->_pos);
    w.add("rpm", car->_enginerpm * RAD_TO_RPM);
    w.add("speedX", car->_speed_x * MS_TO_KMH);
    w.add("speedY", car->_speed_y * MS_TO_KMH);
    w.add("speedZ", car->_speed_z * MS_TO_KMH);
    w.add("track", track, scr::N_TRACK);
    w.add("trackPos", track_pos);
    w.add("wheelSpinVel", spin, 4);
    w.add("z", car->_pos_Z - RtTrackHeightL(&pos));
    w.add("focus", focus, scr::N_FOCUS);
    if (!w.ok()) fprintf(stderr, "kerb_scr: sensor message truncated at %zu bytes\n", w.length());
}

void apply_actions(const Bot &b, tCarElt *car) {
    int top = car->_gearNb > 1 ? car->_gearNb - 1 : 6; /* _gearNb counts neutral and 1..top */
    int gear = b.act.gear;
    if (gear > top) gear = top;
    if (gear < -1) gear = -1;
    car->_steerCmd = (tdble)b.act.steer;
    car->_accelCmd = (tdble)b.act.accel;
    car->_brakeCmd = (tdble)b.act.brake;
    car->_clutchCmd = (tdble)b.act.clutch;
    car->_gearCmd = gear;
}

void hold_car(tCarElt *car) {
    car->_steerCmd = 0;
    car->_accelCmd = 0;
    car->_brakeCmd = 1;
    car->_clutchCmd = 0;
}

/* A client asked for a restart: tell every client, end the race for every car. */
void end_race_on_request(tSituation *s) {
    g_restart_requested = true;
    bool last = g_race_no >= g_cfg.races;
    for (int i = 0; i < NBBOTS; i++) {
        Bot &o = g_bots[i];
        if (o.sock >= 0 && o.identified && !o.done) {
            send_text(o, last ? "***shutdown***" : "***restart***");
            o.done = true;
            o.identified = false;
        }
    }
    for (int i = 0; i < s->_ncars; i++) s->cars[i]->_state |= RM_CAR_STATE_FINISH;
    s->_raceState = RM_RACE_ENDED;
    if (last) {
        fprintf(stderr, "kerb_scr: restart asked in the last race of the race file (KERB_SCR_RACES=%d): "
                        "sent ***shutdown***\n", g_cfg.races);
    }
}

/* ---- the robot interface ---------------------------------------------------------------- */

void rb_new_track(int index, tTrack *track, void * /*carHandle*/, void **carParmHandle,
                  tSituation * /*s*/) {
    g_bots[index].track = track;
    *carParmHandle = NULL; /* the car's default setup */
}

void rb_new_race(int index, tCarElt *car, tSituation * /*s*/) {
    if (!g_race_active) {
        g_race_active = true;
        g_race_no++;
        g_restart_requested = false;
    }
    Bot &b = g_bots[index];
    b.dist_raced = 0.0;
    b.have_prev = false;
    b.focus_next = -1e30; /* a focus reading is allowed at once, also before the start */
    b.done = false;
    b.steps = 0;
    b.timeouts = 0;
    b.rejected = b.foreign = b.rejected_since = b.foreign_since = 0;
    b.foreign_said = false;
    b.warned_at = -1e30;
    scr::default_actions(&b.act);
    open_socket(index);
    wait_identified(index);
    hold_car(car);
}

void rb_drive(int index, tCarElt *car, tSituation *s) {
    log_cars(s, false);
    Bot &b = g_bots[index];
    if (b.done || !b.identified || g_restart_requested) {
        hold_car(car);
        return;
    }
    char out[scr::MAX_MSG];
    char in[scr::MAX_MSG + 1];
    compute_sensors(b, car, s, out, sizeof out);
    send_text(b, out);
    b.steps++;
    const double deadline = now_s() + g_cfg.timeout_ms / 1000.0;
    for (;;) {
        int wait_ms = g_cfg.timeout_ms;
        if (wait_ms >= 0) { /* one budget for the step, whatever else arrives meanwhile */
            double left_ms = (deadline - now_s()) * 1000.0;
            wait_ms = left_ms > 0 ? (int)ceil(left_ms) : 0;
        }
        double warn_at = 0.0;
        if (g_cfg.stall_warn_s > 0) { /* wake up to say that the race waits */
            warn_at = (b.last_usable > b.warned_at ? b.last_usable : b.warned_at) + g_cfg.stall_warn_s;
            double to_warn_ms = (warn_at - now_s()) * 1000.0;
            int w = to_warn_ms > 0 ? (int)ceil(to_warn_ms) : 0;
            if (wait_ms < 0 || w < wait_ms) wait_ms = w;
        }
        sockaddr_in from;
        int n = receive(b, in, sizeof in, wait_ms, &from);
        if (n == 0) {
            double now = now_s();
            if (g_cfg.stall_warn_s > 0 && now >= warn_at - 1e-3) {
                char peer[64];
                fprintf(stderr,
                        "kerb_scr: car %d: no usable answer from its client %s for %.0f s (%ld datagram(s) "
                        "without an action rejected, %ld from other addresses ignored); %s\n",
                        index, peer_text(b.client, peer, sizeof peer), now - b.last_usable,
                        b.rejected_since, b.foreign_since,
                        g_cfg.timeout_ms < 0 ? "the race waits for it (KERB_SCR_TIMEOUT_MS lets it go on)"
                                             : "its previous actions stay in force");
                fflush(stderr);
                b.warned_at = now;
            }
            if (g_cfg.timeout_ms >= 0 && now >= deadline - 0.0005) {
                b.timeouts++;
                fprintf(stderr, "Timeout for client answer\n");
                break; /* the previous actions stay in force */
            }
            continue;
        }
        if (!same_peer(from, b.client)) {
            /* As TORCS: identification is before the race; another address neither takes the
             * car over nor drives it. */
            b.foreign++;
            b.foreign_since++;
            if (!b.foreign_said) {
                char peer[64], own[64];
                fprintf(stderr,
                        "kerb_scr: car %d: ignoring datagrams from %s: the car's client is %s until "
                        "the race ends or restarts\n",
                        index, peer_text(from, peer, sizeof peer), peer_text(b.client, own, sizeof own));
                fflush(stderr);
                b.foreign_said = true;
            }
            continue;
        }
        if (try_identify(b, index, in, from)) {
            send_text(b, out); /* a client that (re)identifies gets this step's sensors */
            continue;
        }
        scr::Actions a;
        if (scr::parse_actions(in, &a) == 0) { /* not an action message */
            b.rejected++;
            b.rejected_since++;
            continue;
        }
        b.act = a;
        usable(b);
        break;
    }
    apply_actions(b, car);
    if (b.act.meta) {
        hold_car(car);
        log_cars(s, true);
        end_race_on_request(s);
        return;
    }
    if (car->_state & RM_CAR_STATE_FINISH) {
        /* The race is over for this car (laps done): the last sensors went out above. */
        send_text(b, "***shutdown***");
        b.done = true;
        b.identified = false;
    }
}

int rb_pit_cmd(int /*index*/, tCarElt * /*car*/, tSituation * /*s*/) { return ROB_PIT_IM; }

void rb_end_race(int /*index*/, tCarElt * /*car*/, tSituation * /*s*/) {}

void rb_shutdown(int index) {
    /* TORCS 1.3.7 never calls rbEndRace: the end lines of a race that ended by itself go out
     * here, while TORCS still holds the race's cars (it frees them after these calls). */
    if (g_logged_race == g_race_no) log_cars(g_logged_situation, true);
    g_logged_situation = NULL;
    Bot &b = g_bots[index];
    if (b.sock >= 0 && b.identified && !b.done) {
        send_text(b, g_restart_requested ? "***restart***" : "***shutdown***");
        b.identified = false;
    }
    b.done = true;
    if (g_cfg.verbose) {
        fprintf(stderr,
                "kerb_scr: car %d race %d ended after %ld steps, %ld timeouts, %ld rejected and "
                "%ld foreign datagrams\n",
                index, g_race_no, b.steps, b.timeouts, b.rejected, b.foreign);
    }
    g_race_active = false;
}

int init_func_pt(int index, void *pt) {
    tRobotItf *itf = (tRobotItf *)pt;
    itf->rbNewTrack = rb_new_track;
    itf->rbNewRace = rb_new_race;
    itf->rbDrive = rb_drive;
    itf->rbPitCmd = rb_pit_cmd;
    itf->rbEndRace = rb_end_race;
    itf->rbShutdown = rb_shutdown;
    itf->index = index;
    load_config();
    init_bots();
    open_socket(index); /* as early as possible, so that a client's first init is queued */
    return 0;
}

}  // namespace

#define KERB_SCR_EXPORT extern "C" __attribute__((visibility("default")))

/* Module entry point: TORCS looks it up by the library's file name. */
KERB_SCR_EXPORT int kerb_scr(tModInfo *modInfo) {
    load_config();
    init_bots();
    memset(modInfo, 0, NBBOTS * sizeof(tModInfo));
    for (int i = 0; i < NBBOTS; i++) {
        char name[32];
        snprintf(name, sizeof name, "kerb_scr %d", i);
        modInfo[i].name = strdup(name);
        modInfo[i].desc = strdup("SCR bridge: a UDP client drives this car (kerb)");
        modInfo[i].fctInit = init_func_pt;
        modInfo[i].gfId = ROB_IDENT;
        modInfo[i].index = i;
    }
    return 0;
}

/* Called by TORCS before it unloads the module, after the race's rbShutdown calls. */
KERB_SCR_EXPORT int kerb_scrShut(void) {
    if (!g_restart_requested && g_race_no < g_cfg.races) {
        /* The race ended by itself (laps done): ***shutdown*** went out; TORCS would go on with
         * the race file's next race (kept for restarts), so quit as the protocol says. */
        printf("kerb_scr: race %d ended, quitting TORCS\n", g_race_no);
        fflush(stdout);
        fflush(stderr);
        exit(0);
    }
    return 0;
}
