// ubswarm controlling program for the Arduino Uno (ATmega328P).
//
// A serial IO-slave: it serves the HAL operations (open, close, read, write,
// get/set attributes, lock) over the framed protocol of ../protocol.def at
// 115200 baud, runs the polling routine when the poll button on D2 changes
// state, and reports scans and device errors asynchronously.  The logic lives
// in the portable core (../core); this file binds it to the Arduino core.
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/sleep.h>

#include "node.h"
#include "assignments.h"  // UBS_ASSIGNMENTS: the initial pin assignments (from the fleet file)

namespace {

// --- servo pulses on any digital pin: Timer1, 8 slots of 2.5 ms = one 20 ms frame ---
const uint8_t kSlots = 8;
const uint16_t kSlotTicks = 5000;  // 2.5 ms at 0.5 us per tick (prescaler 8)
volatile uint8_t* servo_port[kSlots];
uint8_t servo_mask[kSlots];
uint8_t servo_pin[kSlots];
volatile uint16_t servo_ticks[kSlots];  // 0: slot unused
volatile uint8_t slot = 0;
volatile uint8_t phase = 0;
volatile uint16_t slot_start = 0;

void servo_begin() {
    TCCR1A = 0;
    TCCR1B = _BV(CS11);
    slot_start = TCNT1 + kSlotTicks;
    OCR1A = slot_start;
    TIFR1 = _BV(OCF1A);
    TIMSK1 |= _BV(OCIE1A);
}

void servo_set(uint8_t pin, uint16_t us) {
    int8_t free_slot = -1;
    for (uint8_t i = 0; i < kSlots; ++i) {
        if (servo_ticks[i] && servo_pin[i] == pin) {
            if (us) {
                noInterrupts();
                servo_ticks[i] = us * 2;
                interrupts();
            } else {
                noInterrupts();
                servo_ticks[i] = 0;
                *servo_port[i] &= ~servo_mask[i];
                interrupts();
            }
            return;
        }
        if (!servo_ticks[i] && free_slot < 0) free_slot = i;
    }
    if (!us || free_slot < 0) return;
    pinMode(pin, OUTPUT);
    digitalWrite(pin, LOW);
    noInterrupts();
    servo_pin[free_slot] = pin;
    servo_port[free_slot] = portOutputRegister(digitalPinToPort(pin));
    servo_mask[free_slot] = digitalPinToBitMask(pin);
    servo_ticks[free_slot] = us * 2;
    interrupts();
}

}  // namespace

ISR(TIMER1_COMPA_vect) {
    uint8_t s = slot;
    if (phase == 0 && servo_ticks[s]) {
        *servo_port[s] |= servo_mask[s];
        OCR1A = slot_start + servo_ticks[s];
        phase = 1;
        return;
    }
    if (phase == 1) *servo_port[s] &= ~servo_mask[s];
    phase = 0;
    slot = (s + 1) % kSlots;
    slot_start += kSlotTicks;
    OCR1A = slot_start;
}

namespace {

class AvrIo : public ubs::Io {
public:
    void pin_output(uint8_t pin) override { pinMode(pin, OUTPUT); }
    void pin_input(uint8_t pin, bool pullup) override { pinMode(pin, pullup ? INPUT_PULLUP : INPUT); }
    void write_pin(uint8_t pin, bool high) override { digitalWrite(pin, high ? HIGH : LOW); }
    bool read_pin(uint8_t pin) override { return digitalRead(pin) == HIGH; }
    uint16_t analog(uint8_t pin) override { return (uint16_t)analogRead(pin); }
    uint32_t pulse_in(uint8_t pin, bool level, uint32_t timeout_us) override {
        // micros()-timed, so interrupts (UART, millis, servo) do not shorten the measured width
        return pulseInLong(pin, level ? HIGH : LOW, timeout_us);
    }
    bool wait_for(uint8_t pin, bool level, uint32_t timeout_us) override {
        uint32_t t0 = micros();
        while ((digitalRead(pin) == HIGH) != level)
            if (micros() - t0 > timeout_us) return false;
        return true;
    }
    void delay_us(uint16_t us) override { delayMicroseconds(us); }
    uint32_t millis() override { return ::millis(); }
    void servo(uint8_t pin, uint16_t us) override { servo_set(pin, us); }
    void send(const uint8_t* data, uint8_t len) override { Serial.write(data, len); }
    void uid(uint8_t* out) override {
        // The id lives in EEPROM bytes 0..7 (`ubswarm flash --uid` or the simulator may preset it);
        // a blank EEPROM gets one made from ADC noise and the clock, kept from then on.
        eeprom_read_block(out, (const void*)0, UBS_UID_LEN);
        bool blank = true;
        for (uint8_t i = 0; i < UBS_UID_LEN; ++i) blank = blank && out[i] == 0xFF;
        if (!blank) return;
        uint32_t x = micros() ^ 0x9E3779B9UL;
        for (uint8_t i = 0; i < UBS_UID_LEN; ++i) {
            x ^= (uint32_t)analogRead(A0 + (i % 6)) << (i % 16);
            x = x * 1664525UL + 1013904223UL;
            out[i] = (uint8_t)(x >> 24);
        }
        eeprom_write_block(out, (void*)0, UBS_UID_LEN);
    }
};

const ubs::BoardDesc kUno = {UBS_BOARD_UNO, 4, 13, 14, 19, 2};
const ubs::Assignment kAssignments[] = {UBS_ASSIGNMENTS};

AvrIo io;
ubs::Node node(io, kUno);

// The pin changed state: a press (D2 pulled to GND) asks for a scan, a release does not.
void on_scan_pin() {
    if (digitalRead(kUno.scan_pin) == LOW) node.on_scan_pin_change(millis());
}

// Sleep until the next interrupt (UART byte, millis tick, servo timer) when there is nothing to do.
void idle() {
    noInterrupts();
    if (Serial.available()) {
        interrupts();
        return;
    }
    set_sleep_mode(SLEEP_MODE_IDLE);
    sleep_enable();
    interrupts();
    sleep_cpu();  // the instruction after sei runs before any interrupt: no lost wake-up
    sleep_disable();
}

}  // namespace

void setup() {
    Serial.begin(UBS_BAUD);
    pinMode(kUno.scan_pin, INPUT_PULLUP);  // the button pulls D2 to GND
    attachInterrupt(digitalPinToInterrupt(kUno.scan_pin), on_scan_pin, CHANGE);
    servo_begin();
    node.begin(kAssignments, sizeof kAssignments / sizeof kAssignments[0]);
}

void loop() {
    while (Serial.available()) node.feed((uint8_t)Serial.read());
    node.poll();
    idle();
}
