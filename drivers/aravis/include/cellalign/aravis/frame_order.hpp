// Which trigger a frame answers, decided from the host's wall-clock stamp aravis puts on each
// buffer (arv_buffer_get_system_timestamp: g_get_real_time when its first packet arrived).
//
// A frame that started arriving before our trigger was sent answers an earlier trigger (one that
// timed out) and must not be taken for this one. The stamp is wall-clock time, so a clock step
// (NTP, an operator's `date -s`, a PTP master change) between trigger and frame makes the
// comparison meaningless: a step backwards would discard the right frame until the timeout, a
// step forwards could accept an old one. The step is seen by comparing the wall clock against
// CLOCK_MONOTONIC at the trigger and now; when they have drifted apart by more than the
// tolerance the capture is refused and says why (the PLC captures again; nothing else is lost).
#pragma once

#include <cstdint>

namespace cellalign::aravis {

struct TriggerClocks {
  std::int64_t real_ns = 0;       // wall clock when the trigger was sent
  std::int64_t monotonic_ns = 0;  // CLOCK_MONOTONIC at the same moment
};

enum class FrameOrder : std::uint8_t {
  answers_trigger,  // stamped at or after the trigger: this capture's frame
  earlier_trigger,  // stamped before it: requeue and keep waiting
  clock_stepped,    // the wall clock was stepped since the trigger: undecidable, refuse
};

// step_ns (out): how far the wall clock moved against the monotonic clock since the trigger.
constexpr FrameOrder order_of_frame(std::uint64_t buffer_real_ns, const TriggerClocks& trigger, std::int64_t real_now_ns,
                                    std::int64_t monotonic_now_ns, std::int64_t tolerance_ns,
                                    std::int64_t& step_ns) noexcept {
  step_ns = (real_now_ns - trigger.real_ns) - (monotonic_now_ns - trigger.monotonic_ns);
  if (step_ns > tolerance_ns || step_ns < -tolerance_ns) return FrameOrder::clock_stepped;
  return static_cast<std::int64_t>(buffer_real_ns) < trigger.real_ns ? FrameOrder::earlier_trigger
                                                                     : FrameOrder::answers_trigger;
}

}  // namespace cellalign::aravis
