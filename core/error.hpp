#pragma once
// The one exception hierarchy of SelfTune (after libfranka): thrown only outside the loop, in
// parsing, start-up, driver configuration and storage, never by a sample step. Each kind is a
// type, so the HTTP layer maps it to a status by type and never by message text.

#include <stdexcept>
#include <string>

namespace selftune {

class Error : public std::runtime_error {
 public:
  enum class Kind {
    input,      ///< the request or file is invalid; nothing was changed
    busy,       ///< valid, but conflicts with what is running (a run is recording)
    not_found,  ///< no such resource
    driver,     ///< the hardware or its driver failed
    storage,    ///< a log or metadata file could not be written
    unavailable,  ///< a bounded resource is in use (too many waits); try again later
  };
  using std::runtime_error::runtime_error;
  [[nodiscard]] virtual Kind kind() const noexcept = 0;
};

/// Bad input, with the offending field's dotted path ("events[2].prbs.amplitude").
class InputError : public Error {
 public:
  InputError(std::string field, const std::string& message) : Error(message), field_(std::move(field)) {}
  [[nodiscard]] Kind kind() const noexcept override { return Kind::input; }
  [[nodiscard]] const std::string& field() const { return field_; }

 private:
  std::string field_;
};

class BusyError : public Error {
 public:
  using Error::Error;
  [[nodiscard]] Kind kind() const noexcept override { return Kind::busy; }
};

class NotFoundError : public Error {
 public:
  using Error::Error;
  [[nodiscard]] Kind kind() const noexcept override { return Kind::not_found; }
};

/// Opening, configuring or activating a driver failed.
class DriverError : public Error {
 public:
  using Error::Error;
  [[nodiscard]] Kind kind() const noexcept override { return Kind::driver; }
};

/// A file under the log folder could not be created, written or renamed; the message names
/// the operation and the system's reason ("log write: No space left on device").
class StorageError : public Error {
 public:
  using Error::Error;
  [[nodiscard]] Kind kind() const noexcept override { return Kind::storage; }
};

class UnavailableError : public Error {
 public:
  using Error::Error;
  [[nodiscard]] Kind kind() const noexcept override { return Kind::unavailable; }
};

}  // namespace selftune
