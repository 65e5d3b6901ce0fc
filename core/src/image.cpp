#include "cellalign/image.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>

namespace cellalign {

double target_crop_half_px(double outer_semi_major_px) noexcept {
  if (!std::isfinite(outer_semi_major_px) || outer_semi_major_px <= 0) return 16.0;
  return std::clamp(1.45 * outer_semi_major_px, 16.0, 700.0);
}

ImageCrop crop_square(const ImageView& frame, double u, double v, double half_px) {
  ImageCrop out;
  if (frame.data == nullptr || frame.width <= 0 || frame.height <= 0 || !std::isfinite(u) || !std::isfinite(v) ||
      !std::isfinite(half_px))
    return out;
  const double side_d = std::clamp(std::round(2 * half_px), 8.0, 4096.0);
  const double x0_d = std::round(u - side_d / 2), y0_d = std::round(v - side_d / 2);
  // Far outside the frame (or beyond int): nothing to cut.
  if (x0_d >= frame.width || y0_d >= frame.height || x0_d + side_d <= 0 || y0_d + side_d <= 0) return out;
  const int side = static_cast<int>(side_d);
  const int x0 = static_cast<int>(x0_d), y0 = static_cast<int>(y0_d);
  const int left = std::max(0, x0), top = std::max(0, y0);
  const int right = std::min(frame.width, x0 + side), bottom = std::min(frame.height, y0 + side);
  const int bpp = frame.bytes_per_pixel == 2 ? 2 : 1;
  out.x0 = left;
  out.y0 = top;
  out.image.width = right - left;
  out.image.height = bottom - top;
  out.image.bytes_per_pixel = bpp;
  const std::size_t row_bytes = static_cast<std::size_t>(out.image.width) * static_cast<std::size_t>(bpp);
  out.image.pixels.resize(row_bytes * static_cast<std::size_t>(out.image.height));
  for (int y = top; y < bottom; ++y)
    std::memcpy(out.image.pixels.data() + static_cast<std::size_t>(y - top) * row_bytes,
                frame.data + static_cast<std::size_t>(y) * frame.stride + static_cast<std::size_t>(left) * static_cast<std::size_t>(bpp),
                row_bytes);
  return out;
}

}  // namespace cellalign
