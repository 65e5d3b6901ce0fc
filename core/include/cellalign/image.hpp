// A non-owning view of a grey image (Mono8 or 16-bit), so the domain's interfaces do not pull
// OpenCV into every translation unit.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace cellalign {

struct ImageView {
  const std::uint8_t* data = nullptr;  // first byte of row 0
  int width = 0;
  int height = 0;
  int bytes_per_pixel = 1;   // 1 (Mono8) or 2 (16-bit little endian, Mono12/16 as delivered)
  std::size_t stride = 0;    // bytes from one row to the next
};

// An owning grey image (8 or 16 bit).
struct GreyImage {
  int width = 0;
  int height = 0;
  int bytes_per_pixel = 1;
  std::vector<std::uint8_t> pixels;  // row-major, stride = width * bytes_per_pixel
  ImageView view() const noexcept {
    return {pixels.data(), width, height, bytes_per_pixel, static_cast<std::size_t>(width) * static_cast<std::size_t>(bytes_per_pixel)};
  }
};

}  // namespace cellalign
