#pragma once
// A file written whole or not at all: a temporary file beside it, checked writes, fsync,
// rename. For the small JSON files the server keeps (run metadata, presets).

#include <fcntl.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <filesystem>
#include <string>

#include "core/error.hpp"

namespace selftune {

/// Throws StorageError ("<what> presets.json: No space left on device"); the old file is then
/// untouched.
inline void write_file_atomically(const std::filesystem::path& path, const std::string& text,
                                  const std::string& what = "metadata write") {
  const std::filesystem::path tmp = path.string() + ".tmp";
  const std::string name = path.filename().string();
  const int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) throw StorageError(what + " " + name + ": " + std::strerror(errno));
  const char* data = text.data();
  std::size_t left = text.size();
  int error = 0;
  while (left > 0 && error == 0) {
    const ssize_t n = ::write(fd, data, left);
    if (n < 0 && errno == EINTR) continue;
    if (n <= 0) {
      error = n < 0 ? errno : EIO;
    } else {
      data += n;
      left -= static_cast<std::size_t>(n);
    }
  }
  if (error == 0 && ::fsync(fd) != 0 && errno != EINVAL) error = errno;
  if (::close(fd) != 0 && error == 0 && errno != EINTR) error = errno;
  if (error == 0 && ::rename(tmp.c_str(), path.c_str()) != 0) error = errno;
  if (error != 0) {
    ::unlink(tmp.c_str());
    throw StorageError(what + " " + name + ": " + std::strerror(error));
  }
}

}  // namespace selftune
