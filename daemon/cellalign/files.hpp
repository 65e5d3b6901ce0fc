// File helpers of the command-line tool: bounded reads and atomic writes.
#pragma once

#include "cellalign/image.hpp"

#include <cstddef>
#include <filesystem>
#include <string>

namespace cellalign::cli {

// Reads a whole file of at most max_bytes. Throws std::runtime_error naming the file.
std::string read_file_bounded(const std::filesystem::path& path, std::size_t max_bytes = 64u << 20);

// Writes through a temporary file in the same directory, fsync, rename, fsync of the directory,
// so a crash leaves either the old or the new file, never half of one. Throws std::runtime_error.
void write_file_atomic(const std::filesystem::path& path, const std::string& contents);

// Reads a PNG or PGM, 8- or 16-bit grey (colour is converted to grey). Throws std::runtime_error
// naming the file when it cannot be read or is not an image.
GreyImage read_grey_image(const std::filesystem::path& path);

// Writes an 8- or 16-bit grey PNG atomically. Throws std::runtime_error naming the file.
void write_grey_png(const std::filesystem::path& path, const GreyImage& image);

// Exit codes shared by every subcommand.
inline constexpr int kExitOk = 0;
inline constexpr int kExitSolveFailed = 1;  // the input was fine, no trustworthy solution
inline constexpr int kExitBadInput = 2;     // unreadable or invalid input, bad usage

}  // namespace cellalign::cli
