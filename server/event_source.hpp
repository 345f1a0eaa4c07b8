#pragma once
// The source side of one live-stream response: the HTTP layer pulls what is queued when woken,
// and says when the connection ended. Implemented by the stream hub's clients.

#include <functional>
#include <memory>
#include <string>
#include <vector>

namespace selftune {

/// One event, serialized once for every client in both of the stream's framings.
struct StreamEvent {
  std::string sse;   ///< Server-Sent Events: "event: samples\ndata: {...}\n\n"
  std::string json;  ///< a WebSocket text message: {"event": "samples", "data": {...}}

  /// `type` is a plain word; `data` one line of JSON.
  static std::shared_ptr<const StreamEvent> make(const std::string& type, const std::string& data,
                                                 const std::string& sse_prefix = "") {
    auto e = std::make_shared<StreamEvent>();
    e->sse = sse_prefix + "event: " + type + "\ndata: " + data + "\n\n";
    e->json = "{\"event\":\"" + type + "\",\"data\":" + data + "}";
    return e;
  }
};

class EventSource {
 public:
  using Event = std::shared_ptr<const StreamEvent>;
  virtual ~EventSource() = default;
  /// Moves every queued event to `out`. False when the stream must end (the client fell too
  /// far behind, or the server is shutting down). Called by one thread at a time.
  virtual bool take(std::vector<Event>& out) = 0;
  /// `wake` is called, from any thread and with no lock held, whenever events are queued.
  virtual void set_wake(std::function<void()> wake) = 0;
  /// The connection ended; `stalled`: the client stopped reading (a write timed out).
  virtual void closed(bool stalled) = 0;
};

}  // namespace selftune
