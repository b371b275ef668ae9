/* Message codes, error codes and constants of the ubswarm serial protocol.
 * Everything here comes from ../protocol.def (the one shared table). */
#ifndef UBSWARM_PROTOCOL_H
#define UBSWARM_PROTOCOL_H

#include <stdint.h>

#define UBS_CONST(name, value, doc) UBS_##name = (value),
enum ubs_const : uint32_t {
#include "../protocol.def"
};

#define UBS_MSG(name, value, doc) UBS_MSG_##name = (value),
enum ubs_msg : uint8_t {
#include "../protocol.def"
};

#define UBS_ERR(name, value, doc) UBS_ERR_##name = (value),
enum ubs_err : uint8_t {
#include "../protocol.def"
};

#define UBS_KIND(name, value, doc) UBS_KIND_##name = (value),
enum ubs_kind : uint8_t {
#include "../protocol.def"
};

#define UBS_STATE(name, value, doc) UBS_STATE_##name = (value),
enum ubs_state : uint8_t {
#include "../protocol.def"
};

#define UBS_ATTR(name, value, doc) UBS_ATTR_##name = (value),
enum ubs_attr : uint8_t {
#include "../protocol.def"
};

#define UBS_BOARD(name, value, doc) UBS_BOARD_##name = (value),
enum ubs_board : uint8_t {
#include "../protocol.def"
};

#define UBS_REASON(name, value, doc) UBS_REASON_##name = (value),
enum ubs_reason : uint8_t {
#include "../protocol.def"
};

#endif
