/* Initial pin assignments: {pin, UBS_KIND_*} pairs, from the fleet file.
 * `ubswarm flash --fleet F --robot R` writes its own copy of this file for a robot;
 * the serial bridge also sends the fleet file's assignments after each handshake.
 * An unassigned analog pin with something on it is reported as a sonar. */
#define UBS_ASSIGNMENTS {0, UBS_KIND_NONE}
