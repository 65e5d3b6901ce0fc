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

// A square cut out of a frame around a detected target, taken at capture time while the frame is
// in memory, so the report need not decode the whole frame again (docs/daemon.md, "Crops").
// (x0, y0): the frame pixel of the crop's pixel (0, 0). The square is clipped to the frame.
struct ImageCrop {
  GreyImage image;
  int x0 = 0;
  int y0 = 0;
};

// Half the side of the report's crop around a target whose outermost fitted edge has this semi
// major axis (px): the edge and a margin of 45 %, between 16 and 700 px.
double target_crop_half_px(double outer_semi_major_px) noexcept;

// The square of side round(2 half_px) centred on (u, v) (pixel-centre convention as in the
// report: its first column is round(u - side / 2)), clipped to the frame. An empty image when
// nothing of it lies in the frame. Throws std::bad_alloc only.
ImageCrop crop_square(const ImageView& frame, double u, double v, double half_px);

}  // namespace cellalign
