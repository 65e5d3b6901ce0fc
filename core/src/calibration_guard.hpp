// Internal to the calibration sources: runs a calibration body for a noexcept entry point. An
// exception from OpenCV or the allocator becomes status `failed` with "internal error: ...",
// never std::terminate. `report_of` picks the HandEyeReport/IntrinsicsReport part to mark.
#pragma once

#include <exception>
#include <string>

#include "cellalign/calibration.hpp"

namespace cellalign::detail {

template <class Report, class Body, class Part>
Report run_calibration_guarded(Body&& body, Part&& report_of) noexcept {
  const auto failed = [&](const char* why) noexcept {
    Report r;
    try {
      auto& part = report_of(r);
      part.status = CalibrationStatus::failed;
      part.reason = std::string("internal error: ") + why;
    } catch (...) {
      // Out of memory for the message: the status alone says it.
      report_of(r).status = CalibrationStatus::failed;
    }
    return r;
  };
  try {
    return body();
  } catch (const std::exception& e) {
    return failed(e.what());
  } catch (...) {
    return failed("unknown exception");
  }
}

}  // namespace cellalign::detail
