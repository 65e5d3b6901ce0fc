// Which trigger a frame answers, across wall-clock steps (order_of_frame). The capture loop of
// AravisCamera calls it for every popped buffer; stepping the host's clock in a test would
// disturb the whole machine, so the decision is checked here on the clocks' values.
#include "cellalign/aravis/frame_order.hpp"

#include <gtest/gtest.h>

namespace cellalign::aravis {
namespace {

constexpr std::int64_t kMs = 1'000'000;
constexpr std::int64_t kTolerance = 20 * kMs;
// Trigger sent at wall 1.7e18 ns (2023), monotonic 5000 s.
constexpr TriggerClocks kTrigger{1'700'000'000'000'000'000, 5'000'000 * kMs};

FrameOrder order(std::int64_t buffer_after_trigger_ms, std::int64_t elapsed_ms, std::int64_t wall_step_ms,
                 std::int64_t* step = nullptr) {
  std::int64_t s = 0;
  const auto r = order_of_frame(static_cast<std::uint64_t>(kTrigger.real_ns + buffer_after_trigger_ms * kMs), kTrigger,
                                kTrigger.real_ns + (elapsed_ms + wall_step_ms) * kMs, kTrigger.monotonic_ns + elapsed_ms * kMs,
                                kTolerance, s);
  if (step) *step = s;
  return r;
}

TEST(FrameOrder, FrameStampedAfterTheTriggerAnswersIt) {
  EXPECT_EQ(order(10, 12, 0), FrameOrder::answers_trigger);
  EXPECT_EQ(order(0, 1, 0), FrameOrder::answers_trigger);  // same nanosecond: ours
}

TEST(FrameOrder, FrameStampedBeforeTheTriggerIsAnEarlierOne) {
  EXPECT_EQ(order(-3, 12, 0), FrameOrder::earlier_trigger);
}

TEST(FrameOrder, NtpSlewWithinToleranceChangesNothing) {
  // 500 ppm over a 3 s frame timeout: 1.5 ms.
  EXPECT_EQ(order(2990, 3000, 2), FrameOrder::answers_trigger);
  EXPECT_EQ(order(-1, 3000, -2), FrameOrder::earlier_trigger);
}

TEST(FrameOrder, BackwardStepIsRefusedNotTakenForAnEarlierFrame) {
  // Stepped back one hour after the trigger: the right frame carries a stamp before the trigger.
  std::int64_t step = 0;
  EXPECT_EQ(order(10 - 3'600'000, 12, -3'600'000, &step), FrameOrder::clock_stepped);
  EXPECT_EQ(step, -3'600'000 * kMs);
}

TEST(FrameOrder, ForwardStepIsRefusedNotTakenForThisTriggersFrame) {
  // Stepped forward 30 s: an old buffer might now look newer than the trigger.
  std::int64_t step = 0;
  EXPECT_EQ(order(30'000 - 5, 12, 30'000, &step), FrameOrder::clock_stepped);
  EXPECT_EQ(step, 30'000 * kMs);
}

TEST(FrameOrder, StepJustBeyondToleranceIsSeenInBothDirections) {
  EXPECT_EQ(order(10, 12, 21), FrameOrder::clock_stepped);
  EXPECT_EQ(order(10, 12, -21), FrameOrder::clock_stepped);
  EXPECT_EQ(order(10, 12, 19), FrameOrder::answers_trigger);
}

}  // namespace
}  // namespace cellalign::aravis
