#pragma once
// Fan-out of Server-Sent Events to stream clients. The publisher serializes each event once;
// every client has its own bounded queue, and a client whose queue overflows (it stopped
// reading) is dropped. Locks: the list's mutex and each client's mutex, never one inside the
// other (broadcast copies the list first), and no callback is called with either held.
// Nothing here is ever touched by the real-time thread.

#include <chrono>
#include <cstddef>
#include <deque>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

#include "server/event_source.hpp"

namespace selftune {

class StreamHub {
 public:
  using Event = EventSource::Event;

  StreamHub(std::size_t max_clients, std::size_t max_queued_events);

  /// A new client with `hello` as its first event, or null when the cap is reached.
  std::shared_ptr<EventSource> connect(Event hello);
  /// The same with a hello built by `make_hello`, reused for `max_age`: a client that connects
  /// and leaves in a loop costs one state build per interval, not one per connection.
  std::shared_ptr<EventSource> connect(const std::function<Event()>& make_hello, std::chrono::milliseconds max_age);
  /// The same, and then `backlog()`'s events right after the hello, ahead of every broadcast.
  /// backlog() runs once the client is registered, with no lock held: whatever is broadcast
  /// from then on reaches the client too, so a backlog that is taken from a store fed before
  /// each broadcast (the sample history) leaves no gap; it may overlap the first broadcasts.
  std::shared_ptr<EventSource> connect(const std::function<Event()>& make_hello, std::chrono::milliseconds max_age,
                                       const std::function<std::vector<Event>()>& backlog);
  /// Queues `event` for every client; drops the clients that cannot keep up.
  void broadcast(const Event& event);
  /// Ends every stream; later connects are refused.
  void shutdown();

  [[nodiscard]] std::size_t clients() const;
  [[nodiscard]] std::size_t dropped_total() const;
  [[nodiscard]] std::size_t max_clients() const { return max_clients_; }

 private:
  class Client;
  struct List {
    mutable std::mutex mutex;
    std::vector<std::shared_ptr<Client>> clients;
    std::size_t dropped_total = 0;
    bool shut_down = false;
    Event hello;  ///< the last one built, and when
    std::chrono::steady_clock::time_point hello_built;
  };
  // Shared with the clients, which may outlive the hub inside a connection being torn down.
  std::shared_ptr<List> list_ = std::make_shared<List>();
  std::size_t max_clients_;
  std::size_t max_queued_;
};

}  // namespace selftune
