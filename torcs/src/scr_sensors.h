/*
 * kerb_scr: SCR sensor geometry on TORCS's track segments.
 *
 * Copyright (C) 2026 the kerb authors
 * SPDX-License-Identifier: GPL-2.0-or-later
 */
#ifndef KERB_SCR_SENSORS_H
#define KERB_SCR_SENSORS_H

#include <track.h>

namespace scr {

/* Distance [m] from (x, y) along the world heading `heading` [rad, counter-clockwise from +x]
 * to the first edge of the main track (the road of width seg->width), walking the segments
 * from `seg` (the segment that holds (x, y)) through their start and end lines. Straights
 * are bounded by the lines between their corner vertices, curves by the circles of radius
 * radiusl / radiusr around their centre. Returns max_range when no edge is nearer. */
double ray_to_edge(const tTrackSeg *seg, double x, double y, double heading, double max_range);

/* Opponent sector (0..35) of a bearing [rad, counter-clockwise from the car's heading]:
 * sector k covers bearings in (180 - 10 (k + 1), 180 - 10 k] degrees, so 0 is just left of
 * straight behind, 17 just left of straight ahead, 18 holds straight ahead, 35 is just right
 * of straight behind (the layout of kerb.sim.sensors.sector_of). */
int opponent_sector(double bearing);

}  // namespace scr

#endif
