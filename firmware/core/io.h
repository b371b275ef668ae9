/* What the portable core needs from a board: pins, ADC, timing, servo pulses, the host link.
 * The sketch implements it with the Arduino core; host tests with a scripted fake. */
#ifndef UBSWARM_IO_H
#define UBSWARM_IO_H

#include <stdint.h>

namespace ubs {

class Io {
public:
    virtual void pin_output(uint8_t pin) = 0;
    virtual void pin_input(uint8_t pin, bool pullup) = 0;
    virtual void write_pin(uint8_t pin, bool high) = 0;
    virtual bool read_pin(uint8_t pin) = 0;
    /* ADC counts (0..1023 on the Uno) of an analog pin */
    virtual uint16_t analog(uint8_t pin) = 0;
    /* Width in microseconds of the next pulse at `level`, 0 if none within timeout_us. */
    virtual uint32_t pulse_in(uint8_t pin, bool level, uint32_t timeout_us) = 0;
    /* Wait until the pin reads `level`; false if it did not within timeout_us. */
    virtual bool wait_for(uint8_t pin, bool level, uint32_t timeout_us) = 0;
    virtual void delay_us(uint16_t us) = 0;
    virtual uint32_t millis() = 0;
    /* Drive 50 Hz servo pulses of `us` microseconds on pin; 0 stops them. */
    virtual void servo(uint8_t pin, uint16_t us) = 0;
    /* Write bytes to the host link. */
    virtual void send(const uint8_t* data, uint8_t len) = 0;
    /* The board's unique id (UBS_UID_LEN bytes). */
    virtual void uid(uint8_t* out) = 0;
};

}  // namespace ubs

#endif
