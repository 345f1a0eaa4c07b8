#pragma once
// The source side of one Server-Sent Events response: the HTTP layer pulls what is queued when
// woken, and says when the connection ended. Implemented by the stream hub's clients.

#include <functional>
#include <string>

namespace selftune {

class EventSource {
 public:
  virtual ~EventSource() = default;
  /// Appends every queued event to `out`. False when the stream must end (the client fell too
  /// far behind, or the server is shutting down). Called by one thread at a time.
  virtual bool take(std::string& out) = 0;
  /// `wake` is called, from any thread and with no lock held, whenever events are queued.
  virtual void set_wake(std::function<void()> wake) = 0;
  /// The connection ended; `write_failed`: the client vanished or stopped reading.
  virtual void closed(bool write_failed) = 0;
};

}  // namespace selftune
