#!/usr/bin/env bash
# Install the Debian packages the firmware build, its host tests and the simulator need,
# when they are missing and we may (root with apt-get).  Runs `apt-get update` at most once.
# Exit 0 when everything is there; 2 (with a line saying what to install) when it is not.
set -euo pipefail
# command or file that proves each package is installed
declare -A NEED=(
    [gcc-avr]=/usr/bin/avr-gcc
    [avr-libc]=/usr/lib/avr/include/avr/io.h
    [arduino-core-avr]=/usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h
    [simavr]=/usr/bin/simavr
    [libsimavr-dev]=/usr/include/simavr/sim_avr.h
    [libelf-dev]=/usr/include/libelf.h
    [avrdude]=/usr/bin/avrdude
    [g++]=/usr/bin/g++
    [make]=/usr/bin/make
    [pkg-config]=/usr/bin/pkg-config
)
missing=()
for pkg in "${!NEED[@]}"; do
    [ -e "${NEED[$pkg]}" ] || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "ensure-tools: installing ${missing[*]}" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >&2
    apt-get install -y -qq "${missing[@]}" >&2
    exit 0
fi
echo "ensure-tools: missing ${missing[*]}; install them: sudo apt-get install -y ${missing[*]}" >&2
exit 2
