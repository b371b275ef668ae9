/* Initial pin assignments: {pin, UBS_KIND_*} pairs, from the fleet file.
 * `ubswarm flash --fleet F --robot R` generates a robot's own header and the Makefile
 * includes it first (make ASSIGNMENTS=path), so this default only applies when none is given.
 * The serial bridge also sends the fleet file's assignments after each handshake.
 * An unassigned analog pin with something on it is reported as a sonar. */
#ifndef UBS_ASSIGNMENTS
#define UBS_ASSIGNMENTS {0, UBS_KIND_NONE}
#endif
