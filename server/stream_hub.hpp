#pragma once
// Fan-out of Server-Sent Events to browser clients. The publisher serializes each event once;
// every client has its own bounded queue, and a client whose queue overflows (it stopped
// reading) is dropped. Nothing here is ever touched by the real-time thread.

#include <chrono>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <string>
#include <vector>

namespace selftune {

class StreamHub {
 public:
  struct Client {
    std::mutex mutex;
    std::condition_variable ready;
    std::deque<std::shared_ptr<const std::string>> queue;
    bool dropped = false;  ///< overflowed: the connection is closed
    bool closed = false;   ///< server shutting down
  };

  StreamHub(std::size_t max_clients, std::size_t max_queued_events)
      : max_clients_(max_clients), max_queued_(max_queued_events) {}

  /// A new client, or null when the cap is reached (the caller answers 503).
  std::shared_ptr<Client> connect() {
    std::lock_guard lock(mutex_);
    if (clients_.size() >= max_clients_) return nullptr;
    clients_.push_back(std::make_shared<Client>());
    return clients_.back();
  }

  void disconnect(const std::shared_ptr<Client>& client) {
    std::lock_guard lock(mutex_);
    std::erase(clients_, client);
  }

  /// Queues `event` for every client; drops the clients that cannot keep up.
  void broadcast(const std::shared_ptr<const std::string>& event) {
    std::lock_guard lock(mutex_);
    for (const auto& client : clients_) {
      {
        std::lock_guard client_lock(client->mutex);
        if (client->dropped) continue;
        if (client->queue.size() >= max_queued_) {
          client->dropped = true;
          client->queue.clear();
          ++dropped_total_;
        } else {
          client->queue.push_back(event);
        }
      }
      client->ready.notify_one();
    }
  }

  /// A client whose connection failed (it vanished, or a write timed out): counted as dropped.
  void count_failed_write() {
    std::lock_guard lock(mutex_);
    ++dropped_total_;
  }

  /// Wakes every client so its connection ends.
  void shutdown() {
    std::lock_guard lock(mutex_);
    for (const auto& client : clients_) {
      {
        std::lock_guard client_lock(client->mutex);
        client->closed = true;
      }
      client->ready.notify_one();
    }
  }

  [[nodiscard]] std::size_t clients() {
    std::lock_guard lock(mutex_);
    return clients_.size();
  }
  [[nodiscard]] std::size_t dropped_total() {
    std::lock_guard lock(mutex_);
    return dropped_total_;
  }
  [[nodiscard]] std::size_t max_clients() const { return max_clients_; }

 private:
  std::mutex mutex_;
  std::vector<std::shared_ptr<Client>> clients_;
  std::size_t max_clients_;
  std::size_t max_queued_;
  std::size_t dropped_total_ = 0;
};

}  // namespace selftune
