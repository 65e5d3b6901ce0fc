#include "files.hpp"

#include <cerrno>
#include <cstring>
#include <fcntl.h>
#include <fstream>
#include <stdexcept>
#include <unistd.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

namespace cellalign::cli {

std::string read_file_bounded(const std::filesystem::path& path, std::size_t max_bytes) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::runtime_error(path.string() + ": cannot open: " + std::strerror(errno));
  std::string data;
  char buf[65536];
  while (in) {
    in.read(buf, sizeof buf);
    data.append(buf, static_cast<std::size_t>(in.gcount()));
    if (data.size() > max_bytes)
      throw std::runtime_error(path.string() + ": larger than " + std::to_string(max_bytes) + " bytes, refused");
  }
  if (in.bad()) throw std::runtime_error(path.string() + ": read error");
  return data;
}

namespace {
[[noreturn]] void fail(const std::string& what, const std::filesystem::path& p, int error) {
  throw std::runtime_error(p.string() + ": " + what + ": " + std::strerror(error));
}
}  // namespace

void write_file_atomic(const std::filesystem::path& path, const std::string& contents) {
  const std::filesystem::path dir = path.has_parent_path() ? path.parent_path() : std::filesystem::path(".");
  const std::filesystem::path tmp = dir / ("." + path.filename().string() + ".tmp" + std::to_string(getpid()));
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0640);
  if (fd < 0) fail("cannot create temporary file", tmp, errno);
  std::size_t done = 0;
  while (done < contents.size()) {
    const ssize_t n = ::write(fd, contents.data() + done, contents.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      const int error = errno;  // close and unlink may overwrite it
      ::close(fd);
      ::unlink(tmp.c_str());
      fail("write failed", tmp, error);
    }
    done += static_cast<std::size_t>(n);
  }
  if (::fsync(fd) != 0) {
    const int error = errno;
    ::close(fd);
    ::unlink(tmp.c_str());
    fail("fsync failed", tmp, error);
  }
  ::close(fd);
  if (::rename(tmp.c_str(), path.c_str()) != 0) {
    const int error = errno;
    ::unlink(tmp.c_str());
    fail("rename failed", path, error);
  }
  const int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    ::fsync(dfd);
    ::close(dfd);
  }
}

GreyImage read_grey_image(const std::filesystem::path& path) {
  // Bounded like every input: a frame of this camera class is a few MB.
  const std::string bytes = read_file_bounded(path, 256u << 20);
  cv::Mat img;
  try {
    img = cv::imdecode(cv::Mat(1, static_cast<int>(bytes.size()), CV_8U, const_cast<char*>(bytes.data())),
                       cv::IMREAD_UNCHANGED);
    if (!img.empty() && img.channels() == 3) cv::cvtColor(img, img, cv::COLOR_BGR2GRAY);
    if (!img.empty() && img.channels() == 4) cv::cvtColor(img, img, cv::COLOR_BGRA2GRAY);
  } catch (const cv::Exception& e) {
    throw std::runtime_error(path.string() + ": cannot decode the image: " + e.what());
  }
  if (img.empty() || img.channels() != 1 || (img.depth() != CV_8U && img.depth() != CV_16U))
    throw std::runtime_error(path.string() + ": not an 8- or 16-bit grey PNG or PGM");
  GreyImage out;
  out.width = img.cols;
  out.height = img.rows;
  out.bytes_per_pixel = static_cast<int>(img.elemSize());
  const std::size_t row = static_cast<std::size_t>(img.cols) * img.elemSize();
  out.pixels.resize(row * static_cast<std::size_t>(img.rows));
  for (int r = 0; r < img.rows; ++r) std::memcpy(out.pixels.data() + row * static_cast<std::size_t>(r), img.ptr(r), row);
  return out;
}

void write_grey_png(const std::filesystem::path& path, const GreyImage& image) {
  const int type = image.bytes_per_pixel == 2 ? CV_16U : CV_8U;
  const cv::Mat mat(image.height, image.width, type, const_cast<std::uint8_t*>(image.pixels.data()));
  std::vector<std::uint8_t> png;
  try {
    if (!cv::imencode(".png", mat, png)) throw std::runtime_error("encoder refused");
  } catch (const std::exception& e) {
    throw std::runtime_error(path.string() + ": cannot encode PNG: " + e.what());
  }
  write_file_atomic(path, std::string(png.begin(), png.end()));
}

}  // namespace cellalign::cli
