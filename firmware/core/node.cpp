#include "node.h"

#include <string.h>

namespace ubs {

namespace {

const uint16_t kAnalogAbsent = 1000;  /* with the pull-up on, an empty analog pin reads ~1023 */
const uint32_t kEchoStartUs = 1500;   /* an ultrasonic answers its trigger within this */
const uint32_t kDebounceMs = 30;      /* the button must be still this long before a scan */

void put_i32(uint8_t* out, int32_t v) {
    uint32_t u = (uint32_t)v;
    out[0] = (uint8_t)u;
    out[1] = (uint8_t)(u >> 8);
    out[2] = (uint8_t)(u >> 16);
    out[3] = (uint8_t)(u >> 24);
}

int32_t get_i32(const uint8_t* in) {
    return (int32_t)((uint32_t)in[0] | ((uint32_t)in[1] << 8) | ((uint32_t)in[2] << 16) | ((uint32_t)in[3] << 24));
}

bool is_digital_kind(uint8_t k) { return k == UBS_KIND_ULTRASONIC || k == UBS_KIND_SERVO; }
bool is_analog_kind(uint8_t k) { return k == UBS_KIND_INFRARED || k == UBS_KIND_SONAR; }

}  // namespace

int32_t echo_us_to_mm(uint32_t us) { return (int32_t)((us * 1715UL + 5000UL) / 10000UL); }

uint16_t angle_to_us(int32_t degrees) { return (uint16_t)(544 + (degrees * (2400 - 544) + 90) / 180); }

int32_t us_to_angle(uint16_t us) { return ((int32_t)(us - 544) * 180 + (2400 - 544) / 2) / (2400 - 544); }

Node::Node(Io& io, const BoardDesc& board)
    : io_(io), board_(board), evt_seq_(0), locked_(false), scan_pending_(false), scan_edge_ms_(0), scans_(0),
      echo_timeout_us_(30000) {
    memset(pins_, 0, sizeof pins_);
    for (uint8_t p = 0; p < kMaxPins; ++p) pins_[p].servo_us = 1500;
}

bool Node::is_digital(uint8_t p) const { return p >= board_.digital_first && p <= board_.digital_last; }
bool Node::is_analog(uint8_t p) const { return p >= board_.analog_first && p <= board_.analog_last; }

void Node::begin(const Assignment* assignments, uint8_t count) {
    for (uint8_t i = 0; i < count; ++i) {
        uint8_t p = assignments[i].pin;
        if (p < kMaxPins && (is_digital(p) || is_analog(p))) pins_[p].assigned = assignments[i].kind;
    }
    uint8_t body[UBS_MAX_BODY];
    uint8_t n = hello_body(body);
    send_frame(UBS_MSG_BOOT, evt_seq_++, body, n);
    scan();
    send_scan(UBS_MSG_SCAN_REPORT, evt_seq_++, UBS_REASON_BOOT);
}

void Node::feed(uint8_t byte) {
    if (decoder_.feed(byte)) dispatch(decoder_.frame());
}

void Node::on_scan_pin_change(uint32_t now_ms) {
    scan_edge_ms_ = now_ms;
    scan_pending_ = true;
}

void Node::poll() {
    if (!scan_pending_ || locked_) return;
    if (io_.millis() - scan_edge_ms_ < kDebounceMs) return;
    scan_pending_ = false;
    scan();
    send_scan(UBS_MSG_SCAN_REPORT, evt_seq_++, UBS_REASON_BUTTON);
}

/* --- the polling routine ------------------------------------------------ */

uint8_t Node::probe_digital(uint8_t p) {
    PinState& s = pins_[p];
    if (s.kind == UBS_KIND_SERVO && s.open) return UBS_KIND_SERVO;  /* being driven: leave it be */
    /* a single-pin ultrasonic answers a trigger pulse with an echo */
    io_.pin_output(p);
    io_.write_pin(p, false);
    io_.delay_us(2);
    io_.write_pin(p, true);
    io_.delay_us(5);
    io_.write_pin(p, false);
    io_.pin_input(p, false);
    if (io_.wait_for(p, true, kEchoStartUs)) {
        io_.wait_for(p, false, echo_timeout_us_);
        return UBS_KIND_ULTRASONIC;
    }
    /* a servo's signal input loads the line: it reads low against the internal pull-up */
    io_.pin_input(p, true);
    io_.delay_us(50);
    bool high = io_.read_pin(p);
    io_.pin_input(p, false);
    return high ? UBS_KIND_NONE : UBS_KIND_SERVO;
}

uint8_t Node::probe_analog(uint8_t p) {
    io_.pin_input(p, true);
    io_.delay_us(100);
    uint16_t v = io_.analog(p);
    io_.pin_input(p, false);
    if (v >= kAnalogAbsent) return UBS_KIND_NONE;
    /* the analog class: infra-red or sonar; which of the two is the pin assignment's call */
    return is_analog_kind(pins_[p].assigned) ? pins_[p].assigned : (uint8_t)UBS_KIND_SONAR;
}

uint8_t Node::scan() {
    uint8_t found = 0;
    for (uint8_t p = 0; p < kMaxPins; ++p) {
        if (!is_digital(p) && !is_analog(p)) continue;
        PinState& s = pins_[p];
        uint8_t kind = is_digital(p) ? probe_digital(p) : probe_analog(p);
        if (kind != UBS_KIND_NONE) {
            if (s.kind != kind && s.open) {
                if (s.kind == UBS_KIND_SERVO) io_.servo(p, 0);
                s.open = 0;
            }
            s.kind = kind;
            s.state = UBS_STATE_OK;
            ++found;
        } else {
            if (s.open && s.kind == UBS_KIND_SERVO) io_.servo(p, 0);
            s.kind = UBS_KIND_NONE;
            s.open = 0;
            s.state = UBS_STATE_ABSENT;
        }
    }
    ++scans_;
    return found;
}

uint8_t Node::scan_body(uint8_t reason, uint8_t* out) {
    uint8_t n = 2;
    uint8_t count = 0;
    for (uint8_t p = 0; p < kMaxPins && n + 3 <= (int)UBS_MAX_BODY; ++p) {
        const PinState& s = pins_[p];
        if (s.kind == UBS_KIND_NONE && s.assigned == UBS_KIND_NONE) continue;
        out[n++] = p;
        out[n++] = s.kind != UBS_KIND_NONE ? s.kind : s.assigned;
        out[n++] = s.kind != UBS_KIND_NONE ? s.state : (uint8_t)UBS_STATE_ABSENT;
        ++count;
    }
    out[0] = reason;
    out[1] = count;
    return n;
}

void Node::send_scan(uint8_t type, uint8_t seq, uint8_t reason) {
    uint8_t body[UBS_MAX_BODY];
    uint8_t n = scan_body(reason, body);
    send_frame(type, seq, body, n);
}

/* --- devices ------------------------------------------------------------ */

void Node::device_failed(uint8_t p, uint8_t err) {
    PinState& s = pins_[p];
    if (s.state == UBS_STATE_FAILED) return;
    s.state = UBS_STATE_FAILED;
    uint8_t body[3] = {p, s.kind, err};
    send_frame(UBS_MSG_DEVICE_ERROR, evt_seq_++, body, 3);
}

void Node::device_ok(uint8_t p) {
    PinState& s = pins_[p];
    if (s.state == UBS_STATE_OK) return;
    s.state = UBS_STATE_OK;
    send_scan(UBS_MSG_SCAN_REPORT, evt_seq_++, UBS_REASON_CHANGE);
}

uint8_t Node::read_device(uint8_t p, int32_t& value) {
    PinState& s = pins_[p];
    switch (s.kind) {
    case UBS_KIND_ULTRASONIC: {
        io_.pin_output(p);
        io_.write_pin(p, false);
        io_.delay_us(2);
        io_.write_pin(p, true);
        io_.delay_us(5);
        io_.write_pin(p, false);
        io_.pin_input(p, false);
        uint32_t us = io_.pulse_in(p, true, echo_timeout_us_);
        if (us == 0) {
            device_failed(p, UBS_ERR_NO_ECHO);
            return UBS_ERR_NO_ECHO;
        }
        s.raw = (int32_t)us;
        value = echo_us_to_mm(us);
        device_ok(p);
        return UBS_ERR_NONE;
    }
    case UBS_KIND_INFRARED:
    case UBS_KIND_SONAR: {
        io_.pin_input(p, true);
        io_.delay_us(100);
        uint16_t probe = io_.analog(p);
        io_.pin_input(p, false);
        if (probe >= kAnalogAbsent) {
            device_failed(p, UBS_ERR_NO_DEVICE);
            return UBS_ERR_NO_DEVICE;
        }
        io_.delay_us(100);
        s.raw = io_.analog(p);
        value = s.raw;
        device_ok(p);
        return UBS_ERR_NONE;
    }
    case UBS_KIND_SERVO:
        value = us_to_angle(s.servo_us);
        return UBS_ERR_NONE;
    default:
        return UBS_ERR_NO_DEVICE;
    }
}

uint8_t Node::write_device(uint8_t p, int32_t value) {
    PinState& s = pins_[p];
    if (s.kind != UBS_KIND_SERVO) return UBS_ERR_READ_ONLY;
    if (value < 0 || value > 180) return UBS_ERR_RANGE;
    s.servo_us = angle_to_us(value);
    io_.servo(p, s.servo_us);
    return UBS_ERR_NONE;
}

uint8_t Node::get_attr(uint8_t p, uint8_t attr, int32_t& value) {
    if (p == UBS_BOARD_PIN) {
        switch (attr) {
        case UBS_ATTR_RX_FRAMES: value = (int32_t)decoder_.frames(); return UBS_ERR_NONE;
        case UBS_ATTR_RX_ERRORS: value = (int32_t)decoder_.rejected(); return UBS_ERR_NONE;
        case UBS_ATTR_UPTIME_MS: value = (int32_t)io_.millis(); return UBS_ERR_NONE;
        case UBS_ATTR_SCANS: value = (int32_t)scans_; return UBS_ERR_NONE;
        case UBS_ATTR_ECHO_TIMEOUT_US: value = (int32_t)echo_timeout_us_; return UBS_ERR_NONE;
        default: return UBS_ERR_BAD_ATTR;
        }
    }
    const PinState& s = pins_[p];
    switch (attr) {
    case UBS_ATTR_KIND: value = s.kind != UBS_KIND_NONE ? s.kind : s.assigned; return UBS_ERR_NONE;
    case UBS_ATTR_STATE: value = s.kind != UBS_KIND_NONE ? s.state : (uint8_t)UBS_STATE_ABSENT; return UBS_ERR_NONE;
    case UBS_ATTR_IS_OPEN: value = s.open; return UBS_ERR_NONE;
    case UBS_ATTR_RAW: value = s.raw; return UBS_ERR_NONE;
    case UBS_ATTR_SERVO_US: value = s.servo_us; return UBS_ERR_NONE;
    default: return UBS_ERR_BAD_ATTR;
    }
}

uint8_t Node::set_attr(uint8_t p, uint8_t attr, int32_t value) {
    if (p == UBS_BOARD_PIN) {
        if (attr != UBS_ATTR_ECHO_TIMEOUT_US) return UBS_ERR_BAD_ATTR;
        if (value < 1000 || value > 60000) return UBS_ERR_RANGE;
        echo_timeout_us_ = (uint32_t)value;
        return UBS_ERR_NONE;
    }
    PinState& s = pins_[p];
    switch (attr) {
    case UBS_ATTR_KIND: {
        uint8_t k = (uint8_t)value;
        if (value < 0 || value > 255) return UBS_ERR_RANGE;
        if (k != UBS_KIND_NONE && !(is_digital(p) ? is_digital_kind(k) : is_analog_kind(k))) return UBS_ERR_BAD_KIND;
        s.assigned = k;
        if (is_analog(p) && s.kind != UBS_KIND_NONE && k != UBS_KIND_NONE) s.kind = k;
        return UBS_ERR_NONE;
    }
    case UBS_ATTR_SERVO_US:
        if (s.kind != UBS_KIND_SERVO) return UBS_ERR_NO_DEVICE;
        if (value < 500 || value > 2500) return UBS_ERR_RANGE;
        s.servo_us = (uint16_t)value;
        if (s.open) io_.servo(p, s.servo_us);
        return UBS_ERR_NONE;
    default:
        return UBS_ERR_BAD_ATTR;
    }
}

/* --- dispatch ----------------------------------------------------------- */

void Node::send_frame(uint8_t type, uint8_t seq, const uint8_t* body, uint8_t len) {
    uint8_t wire[kWireMax];
    size_t n = encode_frame(type, seq, body, len, wire);
    if (n) io_.send(wire, (uint8_t)n);
}

void Node::reply_ok(uint8_t seq, const uint8_t* body, uint8_t len) { send_frame(UBS_MSG_OK, seq, body, len); }

void Node::reply_error(uint8_t seq, uint8_t err, uint8_t request, uint8_t pin) {
    uint8_t body[3] = {err, request, pin};
    send_frame(UBS_MSG_ERROR, seq, body, 3);
}

uint8_t Node::hello_body(uint8_t* out) {
    out[0] = board_.type;
    out[1] = UBS_VERSION;
    out[2] = UBS_FW_MAJOR;
    out[3] = UBS_FW_MINOR;
    out[4] = UBS_FW_PATCH;
    io_.uid(out + 5);
    return 5 + UBS_UID_LEN;
}

void Node::dispatch(const Frame& f) {
    if (f.type >= UBS_MSG_OK) return;  /* a response or report echoed back: not for us */
    uint8_t body[UBS_MAX_BODY];
    const uint8_t pin = f.len ? f.body[0] : 0;
    /* expected body length per request (-1: any) */
    int want = -1;
    switch (f.type) {
    case UBS_MSG_HELLO: case UBS_MSG_SCAN: want = 0; break;
    case UBS_MSG_OPEN: case UBS_MSG_CLOSE: case UBS_MSG_READ: case UBS_MSG_LOCK: want = 1; break;
    case UBS_MSG_WRITE: want = 5; break;
    case UBS_MSG_GET_ATTR: want = 2; break;
    case UBS_MSG_SET_ATTR: want = 6; break;
    case UBS_MSG_PING: break;
    default: reply_error(f.seq, UBS_ERR_UNKNOWN_MSG, f.type, pin); return;
    }
    if (want >= 0 && f.len != want) {
        reply_error(f.seq, UBS_ERR_BAD_LENGTH, f.type, pin);
        return;
    }
    bool pin_op = f.type >= UBS_MSG_OPEN && f.type <= UBS_MSG_SET_ATTR;
    bool board_ok = (f.type == UBS_MSG_GET_ATTR || f.type == UBS_MSG_SET_ATTR) && pin == UBS_BOARD_PIN;
    if (pin_op && !board_ok && (pin >= kMaxPins || !(is_digital(pin) || is_analog(pin)))) {
        reply_error(f.seq, UBS_ERR_BAD_PIN, f.type, pin);
        return;
    }
    uint8_t err = UBS_ERR_NONE;
    int32_t value = 0;
    switch (f.type) {
    case UBS_MSG_HELLO:
        reply_ok(f.seq, body, hello_body(body));
        return;
    case UBS_MSG_PING:
        reply_ok(f.seq, f.body, f.len);
        return;
    case UBS_MSG_SCAN:
        scan();
        reply_ok(f.seq, body, scan_body(UBS_REASON_REQUEST, body));
        return;
    case UBS_MSG_LOCK:
        locked_ = pin != 0;
        reply_ok(f.seq, 0, 0);
        return;
    case UBS_MSG_OPEN: {
        PinState& s = pins_[pin];
        if (s.kind == UBS_KIND_NONE) { err = UBS_ERR_NO_DEVICE; break; }
        if (!s.open && s.kind == UBS_KIND_SERVO) io_.servo(pin, s.servo_us);
        s.open = 1;
        break;
    }
    case UBS_MSG_CLOSE: {
        PinState& s = pins_[pin];
        if (s.open && s.kind == UBS_KIND_SERVO) io_.servo(pin, 0);
        s.open = 0;
        break;
    }
    case UBS_MSG_READ:
        if (pins_[pin].kind == UBS_KIND_NONE) err = UBS_ERR_NO_DEVICE;
        else if (!pins_[pin].open) err = UBS_ERR_NOT_OPEN;
        else err = read_device(pin, value);
        if (!err) {
            body[0] = pin;
            put_i32(body + 1, value);
            reply_ok(f.seq, body, 5);
            return;
        }
        break;
    case UBS_MSG_WRITE:
        if (pins_[pin].kind == UBS_KIND_NONE) err = UBS_ERR_NO_DEVICE;
        else if (!pins_[pin].open) err = UBS_ERR_NOT_OPEN;
        else err = write_device(pin, get_i32(f.body + 1));
        break;
    case UBS_MSG_GET_ATTR:
        err = get_attr(pin, f.body[1], value);
        if (!err) {
            body[0] = pin;
            body[1] = f.body[1];
            put_i32(body + 2, value);
            reply_ok(f.seq, body, 6);
            return;
        }
        break;
    case UBS_MSG_SET_ATTR:
        err = set_attr(pin, f.body[1], get_i32(f.body + 2));
        break;
    }
    if (err) reply_error(f.seq, err, f.type, pin);
    else reply_ok(f.seq, 0, 0);
}

}  // namespace ubs
