/* The controlling program's core: serves the HAL operations over the framed protocol,
 * runs the polling routine, keeps the per-pin device table, sends asynchronous reports. */
#ifndef UBSWARM_NODE_H
#define UBSWARM_NODE_H

#include <stdint.h>

#include "framing.h"
#include "io.h"

namespace ubs {

/* A board's pin layout as the core sees it. */
struct BoardDesc {
    uint8_t type;           /* UBS_BOARD_* */
    uint8_t digital_first;  /* signal pins scanned for ultrasonic/servo */
    uint8_t digital_last;
    uint8_t analog_first;   /* pin numbers of A0.. (scanned for infra-red/sonar) */
    uint8_t analog_last;
    uint8_t scan_pin;       /* the interrupt pin with the poll button */
};

const uint8_t kMaxPins = 20;

struct PinState {
    uint8_t assigned;  /* kind from the fleet file's pin assignment, UBS_KIND_NONE if none */
    uint8_t kind;      /* what the last scan found (UBS_KIND_NONE: nothing) */
    uint8_t state;     /* UBS_STATE_* */
    uint8_t open;
    int32_t raw;       /* last raw reading */
    uint16_t servo_us; /* servo pulse width */
};

/* One initial pin assignment (compiled into the sketch from the fleet file). */
struct Assignment {
    uint8_t pin;
    uint8_t kind;
};

class Node {
public:
    Node(Io& io, const BoardDesc& board);
    /* Apply the initial assignments, announce BOOT, run the first scan. */
    void begin(const Assignment* assignments, uint8_t count);
    /* A byte arrived from the host. */
    void feed(uint8_t byte);
    /* Call from the main loop: runs a button-requested scan once the button settles. */
    void poll();
    /* Call from the interrupt handler of the scan pin (only records the time). */
    void on_scan_pin_change(uint32_t now_ms);

    /* the polling routine: probe every signal pin, update the table; returns entries found */
    uint8_t scan();
    const PinState& pin(uint8_t p) const { return pins_[p]; }
    const FrameDecoder& decoder() const { return decoder_; }
    uint32_t scans() const { return scans_; }
    bool locked() const { return locked_; }

private:
    void dispatch(const Frame& f);
    void reply_ok(uint8_t seq, const uint8_t* body, uint8_t len);
    void reply_error(uint8_t seq, uint8_t err, uint8_t request, uint8_t pin);
    void send_frame(uint8_t type, uint8_t seq, const uint8_t* body, uint8_t len);
    void send_scan(uint8_t type, uint8_t seq, uint8_t reason);
    void device_failed(uint8_t p, uint8_t err);
    void device_ok(uint8_t p);
    uint8_t hello_body(uint8_t* out);
    uint8_t scan_body(uint8_t reason, uint8_t* out);

    bool is_digital(uint8_t p) const;
    bool is_analog(uint8_t p) const;
    uint8_t probe_digital(uint8_t p);
    uint8_t probe_analog(uint8_t p);
    uint8_t read_device(uint8_t p, int32_t& value);
    uint8_t write_device(uint8_t p, int32_t value);
    uint8_t get_attr(uint8_t p, uint8_t attr, int32_t& value);
    uint8_t set_attr(uint8_t p, uint8_t attr, int32_t value);

    Io& io_;
    BoardDesc board_;
    FrameDecoder decoder_;
    PinState pins_[kMaxPins];
    uint8_t evt_seq_;
    bool locked_;
    volatile bool scan_pending_;
    volatile uint32_t scan_edge_ms_;
    uint32_t scans_;
    uint32_t echo_timeout_us_;
};

/* mm from an echo's round-trip width in microseconds (speed of sound 343 m/s) */
int32_t echo_us_to_mm(uint32_t us);
/* servo pulse width for an angle in degrees (0..180 -> 544..2400 us, as the Arduino Servo library) */
uint16_t angle_to_us(int32_t degrees);
int32_t us_to_angle(uint16_t us);

}  // namespace ubs

#endif
