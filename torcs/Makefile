# kerb_scr: the SCR bridge robot for Debian's TORCS 1.3.7.
# Copyright (C) 2026 the kerb authors. SPDX-License-Identifier: GPL-2.0-or-later
#
#   make headers   the TORCS robot API headers into $(TORCS_INCLUDE) (get-headers.sh)
#   make           build/kerb_scr.so
#   make check     the codec and ray-casting unit tests (no TORCS run; needs only the headers)
#   make install   the module and its robot definition where TORCS looks for drivers
#   make uninstall

ROBOT        := kerb_scr
TORCS_INCLUDE ?= /usr/local/include/torcs
TORCS_LIBDIR ?= $(firstword $(wildcard /usr/lib/x86_64-linux-gnu/torcs /usr/lib/*/torcs /usr/lib/torcs /usr/local/lib/torcs) /usr/lib/x86_64-linux-gnu/torcs)
TORCS_DATADIR ?= $(firstword $(wildcard /usr/share/games/torcs /usr/local/share/games/torcs) /usr/share/games/torcs)
BUILD        ?= build

CXX      ?= g++
CXXFLAGS ?= -O2 -g0
CXXFLAGS += -std=gnu++11 -fPIC -fvisibility=hidden -Wall -Wextra -Wno-unused-parameter -I$(TORCS_INCLUDE) -Isrc
LDFLAGS  += -shared -Wl,-z,nodelete -Wl,--no-undefined -L$(TORCS_LIBDIR)/lib -Wl,-rpath,$(TORCS_LIBDIR)/lib
LDLIBS   += -lrobottools -ltgf

SRCS := src/kerb_scr.cpp src/scr_proto.cpp src/scr_sensors.cpp
HDRS := src/scr_proto.h src/scr_sensors.h
OBJS := $(SRCS:src/%.cpp=$(BUILD)/%.o)

.PHONY: all headers check install uninstall clean need-headers need-torcs

all: $(BUILD)/$(ROBOT).so

need-headers:
	@test -f $(TORCS_INCLUDE)/robottools.h || { \
	  echo "kerb_scr: TORCS headers not found in $(TORCS_INCLUDE): run 'make headers' (or ./get-headers.sh DIR and TORCS_INCLUDE=DIR)" >&2; exit 1; }

# The module itself (not the unit tests) also needs TORCS's libraries and plib's headers.
need-torcs: need-headers
	@test -f $(TORCS_LIBDIR)/lib/libtgf.so || { \
	  echo "kerb_scr: TORCS libraries not found in $(TORCS_LIBDIR)/lib: apt-get install torcs" >&2; exit 1; }
	@test -f /usr/include/plib/sg.h || { \
	  echo "kerb_scr: plib headers not found (car.h needs <plib/sg.h>): apt-get install libplib-dev" >&2; exit 1; }

headers:
	./get-headers.sh $(TORCS_INCLUDE)

$(BUILD)/%.o: src/%.cpp $(HDRS) Makefile | need-headers
	@mkdir -p $(BUILD)
	$(CXX) $(CXXFLAGS) -c $< -o $@

$(BUILD)/kerb_scr.o: | need-torcs

$(BUILD)/$(ROBOT).so: $(OBJS) | need-torcs
	$(CXX) $(LDFLAGS) -o $@ $(OBJS) $(LDLIBS)

$(BUILD)/test_scr: tests/test_scr.cpp $(BUILD)/scr_proto.o $(BUILD)/scr_sensors.o
	$(CXX) $(CXXFLAGS) -o $@ $^ -lm

check: $(BUILD)/test_scr
	$(BUILD)/test_scr

install: $(BUILD)/$(ROBOT).so
	install -d $(DESTDIR)$(TORCS_LIBDIR)/drivers/$(ROBOT) $(DESTDIR)$(TORCS_DATADIR)/drivers/$(ROBOT)
	install -m 0644 $(BUILD)/$(ROBOT).so $(DESTDIR)$(TORCS_LIBDIR)/drivers/$(ROBOT)/$(ROBOT).so
	install -m 0644 $(ROBOT).xml $(DESTDIR)$(TORCS_DATADIR)/drivers/$(ROBOT)/$(ROBOT).xml

uninstall:
	rm -rf $(DESTDIR)$(TORCS_LIBDIR)/drivers/$(ROBOT) $(DESTDIR)$(TORCS_DATADIR)/drivers/$(ROBOT)

clean:
	rm -rf $(BUILD)
