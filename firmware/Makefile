# ubswarm firmware: `make` builds the Uno firmware (build/ubswarm.elf, .hex) with avr-gcc and
# Debian's Arduino core; `make host-test` builds and runs the core's unit tests with g++;
# `make sim` builds the simavr harness (build/ubswarm-sim).  `./ensure-tools.sh` installs
# the Debian packages these need.
AVR_CORE ?= /usr/share/arduino/hardware/arduino/avr
BUILD    ?= build
MCU      ?= atmega328p
F_CPU    ?= 16000000L
# a header defining UBS_ASSIGNMENTS (see ubswarm/assignments.h); `ubswarm flash` writes one per robot
ASSIGNMENTS ?= ubswarm/assignments.h

CC      = avr-gcc
CXX     = avr-g++
OBJCOPY = avr-objcopy
SIZE    = avr-size
HOSTCXX ?= g++

CORE_DIR = $(BUILD)/arduino-core
DEFS     = -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -DARDUINO_AVR_UNO -DARDUINO_ARCH_AVR
INCS     = -I$(CORE_DIR) -I$(AVR_CORE)/variants/standard -Icore -Iinclude
OPT      = -Os -ffunction-sections -fdata-sections -Wall
CFLAGS   = $(DEFS) $(INCS) $(OPT) -std=gnu11
CXXFLAGS = $(DEFS) $(INCS) $(OPT) -std=gnu++11 -fno-exceptions -fno-threadsafe-statics -fpermissive
LDFLAGS  = -mmcu=$(MCU) -Os -Wl,--gc-sections

CORE_C   = hooks.c WInterrupts.c wiring.c wiring_analog.c wiring_digital.c wiring_pulse.c wiring_shift.c
CORE_CXX = CDC.cpp HardwareSerial.cpp HardwareSerial0.cpp HardwareSerial1.cpp HardwareSerial2.cpp \
           HardwareSerial3.cpp IPAddress.cpp PluggableUSB.cpp Print.cpp Stream.cpp Tone.cpp USBCore.cpp \
           WMath.cpp WString.cpp abi.cpp main.cpp new.cpp
CORE_S   = wiring_pulse.S
CORE_OBJ = $(addprefix $(BUILD)/core/,$(CORE_C:.c=.c.o) $(CORE_CXX:.cpp=.cpp.o) $(CORE_S:.S=.S.o))
FW_SRC   = core/framing.cpp core/node.cpp
FW_OBJ   = $(addprefix $(BUILD)/fw/,$(notdir $(FW_SRC:.cpp=.o))) $(BUILD)/fw/ubswarm.o
HEADERS  = include/protocol.h protocol.def core/framing.h core/io.h core/node.h

.PHONY: all host-test sim clean size
all: $(BUILD)/ubswarm.hex size

# Debian's Arduino core and Debian's avr-gcc disagree on WString.cpp (DECIMAL_DIG is not
# defined by this compiler's <float.h> in C++11): patch a build-time copy, never the system files.
$(CORE_DIR)/.copied: $(wildcard $(AVR_CORE)/cores/arduino/*)
	@test -d $(AVR_CORE)/cores/arduino || { echo "no Arduino core at $(AVR_CORE); run ./ensure-tools.sh (Debian package arduino-core-avr)" >&2; exit 2; }
	rm -rf $(CORE_DIR) && mkdir -p $(CORE_DIR)
	cp -r $(AVR_CORE)/cores/arduino/. $(CORE_DIR)/
	sed -i 's|^#include <float.h>|#include <float.h>\n#ifndef DECIMAL_DIG\n#define DECIMAL_DIG 9 /* AVR double is 32-bit */\n#endif|' $(CORE_DIR)/WString.cpp
	touch $@

$(BUILD)/core/%.c.o: $(CORE_DIR)/.copied
	@mkdir -p $(dir $@)
	$(CC) $(CFLAGS) -c $(CORE_DIR)/$*.c -o $@
$(BUILD)/core/%.cpp.o: $(CORE_DIR)/.copied
	@mkdir -p $(dir $@)
	$(CXX) $(CXXFLAGS) -c $(CORE_DIR)/$*.cpp -o $@
$(BUILD)/core/%.S.o: $(CORE_DIR)/.copied
	@mkdir -p $(dir $@)
	$(CC) $(DEFS) $(INCS) -x assembler-with-cpp -c $(CORE_DIR)/$*.S -o $@
$(BUILD)/core.a: $(CORE_OBJ)
	rm -f $@ && avr-ar rcs $@ $^

$(BUILD)/fw/%.o: core/%.cpp $(HEADERS) $(CORE_DIR)/.copied
	@mkdir -p $(dir $@)
	$(CXX) $(CXXFLAGS) -c $< -o $@
$(BUILD)/fw/ubswarm.o: ubswarm/ubswarm.ino $(ASSIGNMENTS) $(HEADERS) $(CORE_DIR)/.copied
	@mkdir -p $(dir $@)
	$(CXX) $(CXXFLAGS) -include Arduino.h -include $(ASSIGNMENTS) -x c++ -c $< -o $@

$(BUILD)/ubswarm.elf: $(FW_OBJ) $(BUILD)/core.a
	$(CC) $(LDFLAGS) -o $@ $(FW_OBJ) $(BUILD)/core.a -lm
$(BUILD)/ubswarm.hex: $(BUILD)/ubswarm.elf
	$(OBJCOPY) -O ihex -R .eeprom $< $@
size: $(BUILD)/ubswarm.elf
	$(SIZE) $<

# --- host unit tests of the portable core ----------------------------------
$(BUILD)/host/host_test: test/host_test.cpp $(FW_SRC) $(HEADERS)
	@mkdir -p $(dir $@)
	$(HOSTCXX) -std=c++11 -Wall -Wextra -Werror -g -Icore -Iinclude -o $@ test/host_test.cpp $(FW_SRC)
host-test: $(BUILD)/host/host_test
	$(BUILD)/host/host_test test/vectors.txt

# --- the simavr harness --------------------------------------------------------
SIM_CFLAGS = $(shell pkg-config --cflags simavr simavrparts 2>/dev/null || echo -I/usr/include/simavr -I/usr/include/simavr/parts)
SIM_LIBS   = $(shell pkg-config --libs simavr simavrparts 2>/dev/null || echo -lsimavr -lsimavrparts) -lelf -lutil -lpthread -lm
$(BUILD)/ubswarm-sim: sim/board_sim.c
	@mkdir -p $(dir $@)
	cc -O2 -Wall -std=gnu11 $(SIM_CFLAGS) -o $@ $< $(SIM_LIBS)
sim: $(BUILD)/ubswarm-sim

clean:
	rm -rf $(BUILD)
